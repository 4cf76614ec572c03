"""Validated parameters of the recorder (the `[recorder]` section of a configuration)."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

#: Bounds of the [recorder] values (each keeps its meaning; see the field descriptions).
MAX_BYTES = 1 << 50  # 1 PiB: byte sizes and limits
MAX_ROTATE_S = 7 * 86400.0  # a part per week at the longest
MAX_KEEP_PARTS = 1_000_000
MIN_STATUS_PERIOD_S = 0.01  # status messages at most 100 per second
MAX_STATUS_PERIOD_S = 60.0
MAX_WAIT_S = 120.0  # a wait for the writer longer than this is a lost writer
MIN_WAIT_S = 0.01
MIN_START_TIMEOUT_S = 1.0


class RecorderParams(BaseModel):
    """How the per-cycle log is written: ring sizes, MCAP chunking, rotation, retention, disk policy.

    Sizes are in bytes or records as the field name says, times in seconds. 0 switches a limit off
    where the description says so.
    """

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    directory: str = Field("logs", description="directory of the log files; a relative log path is resolved against it")
    ring_records: int = Field(
        65536,
        ge=8,
        le=1 << 24,
        description="capacity of the shared-memory cycle ring, records (65536 ≈ 13 s at 5 kHz, 31 MiB)",
    )
    event_ring_slots: int = Field(1024, ge=4, le=65536, description="capacity of the event/status ring, messages")
    event_max_bytes: int = Field(
        4096,
        ge=256,
        le=1 << 20,
        description="largest encoded JSON event/status message, bytes; a larger one is shortened and marked truncated",
    )
    chunk_bytes: int = Field(
        1 << 20,
        ge=4096,
        le=64 << 20,
        description="uncompressed MCAP chunk size, bytes; a writer crash loses at most one chunk",
    )
    compression: Literal["zstd", "lz4", "none"] = Field("zstd", description="chunk compression")
    flush_period_s: float = Field(
        1.0,
        gt=0.0,
        le=60.0,
        description="longest time a record waits in an unfinished chunk before it is written, s",
    )
    rotate_bytes: int = Field(
        0,
        ge=0,
        le=MAX_BYTES,
        description="start a new part when the current one reaches this size, bytes (0 = off, else 4096 … 2⁵⁰)",
    )
    rotate_s: float = Field(
        0.0,
        ge=0.0,
        le=MAX_ROTATE_S,
        description="start a new part every this much cycle time (t_s, simulated in lockstep), s "
        f"(0 = off, at most {MAX_ROTATE_S:g} s, a week)",
    )
    keep_parts: int = Field(
        0,
        ge=0,
        le=MAX_KEEP_PARTS,
        description=f"parts of a run kept on disk, the current one included (0 = all, at most {MAX_KEEP_PARTS})",
    )
    max_total_bytes: int = Field(
        0,
        ge=0,
        le=MAX_BYTES,
        description="oldest parts of the run are deleted while the run's parts exceed this, bytes (0 = off, ≤ 2⁵⁰)",
    )
    min_free_bytes: int = Field(
        64 << 20,
        ge=0,
        le=(1 << 63) - 1,
        description="free space below which the disk counts as full and writing stops, bytes (a value above "
        "the disk's size refuses to start: the disk counts as full)",
    )
    on_disk_full: Literal["hold", "continue"] = Field(
        "hold",
        description="when logging stops (disk full or writer lost): 'hold' asks the loop to hold the "
        "arm (Recorder.hold_requested), 'continue' lets it carry on unlogged",
    )
    status_period_s: float = Field(
        1.0,
        ge=MIN_STATUS_PERIOD_S,
        le=MAX_STATUS_PERIOD_S,
        description=f"period of status messages (Recorder.status_due), s of cycle time, "
        f"{MIN_STATUS_PERIOD_S:g}…{MAX_STATUS_PERIOD_S:g} s",
    )
    backpressure_timeout_s: float = Field(
        30.0,
        ge=MIN_WAIT_S,
        le=MAX_WAIT_S,
        description=f"lockstep only: longest wait for ring space before a record is dropped, s, "
        f"{MIN_WAIT_S:g}…{MAX_WAIT_S:g} s",
    )
    start_timeout_s: float = Field(
        15.0,
        ge=MIN_START_TIMEOUT_S,
        le=MAX_WAIT_S,
        description=f"longest wait for the writer process to open the log, s, {MIN_START_TIMEOUT_S:g}…{MAX_WAIT_S:g} s "
        "(starting a process takes a while on a loaded machine)",
    )
    writer_cpus: list[Annotated[int, Field(ge=0, le=1023)]] = Field(
        default_factory=list,
        description="CPUs the writer process may run on (empty = all), e.g. to keep it off the control thread's CPU",
    )

    @model_validator(mode="after")
    def _check(self) -> "RecorderParams":
        if 0 < self.rotate_bytes < 4096:
            raise ValueError(f"rotate_bytes: {self.rotate_bytes} is too small (0 = off, else >= 4096)")
        rotating = self.rotate_bytes > 0 or self.rotate_s > 0
        if self.keep_parts and not rotating:
            raise ValueError(
                "keep_parts needs rotate_bytes or rotate_s: without rotation there is "
                "only the current part, which is never deleted"
            )
        if self.max_total_bytes and not rotating:
            raise ValueError(
                "max_total_bytes needs rotate_bytes or rotate_s: without rotation "
                "there is only the current part, which is never deleted"
            )
        return self
