"""Parameters of the CAN I/O bridge path (config section ``[daq.canbridge]``).

The stable link keys stay in ``[daq]``: ``daq.interface`` (python-can interface: ``virtual``,
``sepa-socket``, ``socketcan``), ``daq.channel`` (bus name, socket path, ``vcan0``/``can0``) and
``daq.emulate_bridge``. Everything about the bridge itself lives here. Defaults follow the CiA 301
predefined connection set and the CiA 401 default PDO mapping (docs/canbridge.md):

====================  ===========  ==========================================================
frame                 COB-ID       content
====================  ===========  ==========================================================
NMT                   0x000        module control, daemon → bridge
SYNC                  0x080        no data (1005h), daemon → bridge, once per cycle
TPDO2                 0x280 + id   analog inputs 6401h sub 1…4, INTEGER16 ×4 (transmission type 1)
TPDO3                 0x380 + id   analog inputs 6401h sub 5…8 (only with more than four inputs)
RPDO1                 0x200 + id   digital outputs 6200h sub 1 (8 bits; the drive-enable bit)
RPDO2                 0x300 + id   analog outputs 6411h sub 1…4, INTEGER16
EMCY                  0x080 + id   bridge emergencies
SDO                   0x600/0x580  + id, configuration at open()
heartbeat             0x700 + id   bridge (1017h) and daemon (0x700 + host_node_id)
====================  ===========  ==========================================================
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from sepa.drivers.canbridge import cia401


class CobIdParams(BaseModel):
    """CAN ids (11-bit) of the process-data frames; ``None`` = the predefined connection set."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    sync: int = Field(cia401.SYNC_COB_ID, ge=0x001, le=0x7FF, description="SYNC COB-ID (1005h)")
    tpdo_ai: int | None = Field(
        None, ge=0x001, le=0x7FF, description="TPDO with analog inputs 1…4 (default TPDO2 0x280 + node)"
    )
    tpdo_ai_high: int | None = Field(
        None, ge=0x001, le=0x7FF, description="TPDO with analog inputs 5…8 (default TPDO3 0x380 + node)"
    )
    rpdo_do: int | None = Field(
        None, ge=0x001, le=0x7FF, description="RPDO with the digital outputs (default RPDO1 0x200 + node)"
    )
    rpdo_ao: int | None = Field(
        None, ge=0x001, le=0x7FF, description="RPDO with the analog outputs (default RPDO2 0x300 + node)"
    )


class BridgeEmulatorParams(BaseModel):
    """The bridge emulator (``daq.emulate_bridge`` or ``sepa emulate canbridge``): a CiA 401 node."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    analog_inputs: int = Field(8, ge=1, le=8, description="6401h entries (fed by the simulated card's inputs 0…n−1)")
    analog_outputs: int = Field(
        4, ge=1, le=4, description="6411h entries (outputs 1…k drive the simulated card's outputs 0…k−1)"
    )
    bus_timing: bool = Field(True, description="delay deliveries by the frames' bus time at bitrate_bit_s")
    stuffing: Literal["exact", "worst", "none"] = Field(
        "exact", description="bit-stuffing estimate of the bus-time accounting"
    )
    processing_delay_s: float = Field(
        5e-5, ge=0.0, le=0.01, description="firmware time from SYNC received to TPDO queued, s"
    )
    plant_step_s: float = Field(
        0.01,
        gt=0.0,
        le=0.1,
        description="realtime sim: the emulator advances the simulated rig (and refreshes 6401h) at least "
        "this often, busy or idle, so no answer waits for a long integration, s",
    )
    record_interval_s: float = Field(
        0.005,
        ge=0.0,
        le=1.0,
        description="record analog-output changes at most this often (drive-enable changes and events always), s",
    )
    record_path: str | None = Field(
        None, description="in-process emulator (daq.emulate_bridge): JSON-lines record file"
    )
    omit_objects: tuple[int, ...] = Field(
        (),
        description="module variant: optional objects the node lacks, from 1016h, 1029h, 6206h, 6207h, 6443h, 6444h "
        "(its built-in fault behaviour then applies: error values 0 / low, pre-operational on an error)",
    )
    fixed_mapping: bool = Field(
        False, description="module variant: PDO mappings (1600h…/1A00h…) read-only at the CiA 401 defaults"
    )
    node_guarding: bool = Field(
        False, description="module variant: offers node guarding (100Ch guard time, 100Dh life time factor)"
    )
    vendor_id: int = Field(0x0000_5E9A, ge=0, le=0xFFFF_FFFF, description="1018h sub 1 (emulator's made-up vendor id)")


#: optional objects a module variant of the emulator may lack (``emulator.omit_objects``)
OMITTABLE_OBJECTS = (0x1016, 0x1029, 0x6206, 0x6207, 0x6443, 0x6444)


class CanBridgeParams(BaseModel):
    """Config ``[daq.canbridge]``: a CiA 401 analog I/O module on CAN, driven by SYNC + PDOs."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    node_id: int = Field(1, ge=1, le=127, description="the bridge's CANopen node id")
    host_node_id: int = Field(
        127, ge=1, le=127, description="the daemon's node id (its heartbeat is COB-ID 0x700 + id)"
    )
    cob_ids: CobIdParams = Field(default_factory=CobIdParams)
    ai_subindices: tuple[int, ...] = Field(
        (1, 2, 3, 4),
        min_length=1,
        max_length=8,
        description="6401h sub-index of each driver analog input, in order (rig: AI0 pot 1, AI1 pot 2, AI2 tach 1, AI3 tach 2)",
    )
    ao_subindices: tuple[int, ...] = Field(
        (1, 2),
        min_length=1,
        max_length=4,
        description="6411h sub-index of each driver analog output (AO0 amplifier 1, AO1 amplifier 2)",
    )
    drive_enable_bit: int = Field(
        0, ge=0, le=7, description="bit of digital output 6200h sub 1 that enables the amplifiers (low = safe)"
    )
    input_counts_per_v: float = Field(
        cia401.DEFAULT_COUNTS_PER_V,
        gt=0.0,
        description="INTEGER16 counts per volt of the analog inputs (±32767 ↔ ±10 V)",
    )
    output_counts_per_v: float = Field(
        cia401.DEFAULT_COUNTS_PER_V,
        gt=0.0,
        description="INTEGER16 counts per volt of the analog outputs (±32767 ↔ ±10 V)",
    )
    daemon_heartbeat_period_ms: int = Field(
        20, ge=1, le=0xFFFF, description="the daemon's heartbeat period (produced from the control cycle), ms"
    )
    daemon_heartbeat_timeout_ms: int = Field(
        100,
        ge=1,
        le=0xFFFF,
        description="bridge's consumer time for the daemon's heartbeat (1016h): outputs zeroed after it, ms",
    )
    bridge_heartbeat_period_ms: int = Field(
        50, ge=1, le=0xFFFF, description="bridge's heartbeat producer time (1017h), ms"
    )
    bridge_heartbeat_timeout_ms: int = Field(
        250,
        ge=1,
        le=0xFFFF,
        description="the daemon's consumer time for the bridge's heartbeat: DriverError('link') after it, ms",
    )
    sdo_timeout_s: float = Field(0.2, gt=0.0, le=10.0, description="time to wait for each SDO response, s")
    boot_timeout_s: float = Field(
        2.0, gt=0.0, le=60.0, description="time to wait for the boot-up after NMT reset communication, s"
    )
    bitrate_bit_s: int = Field(
        1_000_000,
        ge=10_000,
        le=1_000_000,
        description="CAN bitrate for bus-time accounting (set on the link itself), bit/s",
    )
    max_bus_load: float = Field(
        0.7, gt=0.0, le=1.0, description="largest bus load (worst-case stuffing) the loop rate may need, 1"
    )
    error_frame_limit: int = Field(
        128,
        ge=8,
        le=4096,
        description="error-frame score that trips DriverError('link'): +8 per error frame, −1 per good frame (128 = error passive)",
    )
    accept_module_fault_defaults: bool = Field(
        False,
        description="accept a module without 1029h/6206h/6207h/6443h/6444h (or with them read-only): its built-in "
        "fault behaviour is then used, and a warning names each object not configured",
    )
    link_check_syncs: int = Field(
        16, ge=0, le=1000, description="SYNC → TPDO round trips measured at open() (0: no link self-check), cycles"
    )
    max_round_trip_share: float = Field(
        0.75,
        gt=0.0,
        le=1.0,
        description="largest share of the control period the fastest SYNC → TPDO round trip of the check may take, 1",
    )
    rtt_window: int = Field(
        1024, ge=16, le=1_000_000, description="round trips kept for the p50/p99 statistics, cycles"
    )
    emulator: BridgeEmulatorParams = Field(default_factory=BridgeEmulatorParams)

    @model_validator(mode="after")
    def _consistent(self) -> "CanBridgeParams":
        bad = [f"{i:04X}h" for i in self.emulator.omit_objects if i not in OMITTABLE_OBJECTS]
        if bad:
            raise ValueError(
                f"emulator.omit_objects: {', '.join(bad)} cannot be omitted: only "
                f"{', '.join(f'{i:04X}h' for i in OMITTABLE_OBJECTS)} are optional objects the driver has a policy for"
            )
        for name, subs, top in (
            ("ai_subindices", self.ai_subindices, 0xFE),
            ("ao_subindices", self.ao_subindices, 0xFE),
        ):
            if any(not 1 <= s <= top for s in subs):
                raise ValueError(f"{name}: sub-indices must be within 1…254, got {list(subs)}")
            if len(set(subs)) != len(subs):
                raise ValueError(f"{name}: sub-indices must be distinct, got {list(subs)}")
        for what, period, timeout in (
            ("daemon", self.daemon_heartbeat_period_ms, self.daemon_heartbeat_timeout_ms),
            ("bridge", self.bridge_heartbeat_period_ms, self.bridge_heartbeat_timeout_ms),
        ):
            if timeout < 2 * period:
                raise ValueError(
                    f"{what}_heartbeat_timeout_ms ({timeout} ms) must be at least twice "
                    f"{what}_heartbeat_period_ms ({period} ms): one late heartbeat would trip it"
                )
        if self.host_node_id == self.node_id:
            raise ValueError(f"host_node_id and node_id are both {self.node_id}: two nodes cannot share an id")
        for name in ("input_counts_per_v", "output_counts_per_v"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be finite")
        ids = self.can_ids()
        for name in ("sync", "tpdo_ai", "tpdo_ai_high", "rpdo_do", "rpdo_ao"):
            if name == "tpdo_ai_high" and len(self.ai_subindices) <= 4:
                continue
            value = ids[name]
            if cia401.is_restricted_can_id(value) and value != self._predefined(name):
                raise ValueError(f"cob_ids.{name}: 0x{value:03X} is a CAN id CiA 301 reserves (NMT, SDO, heartbeat, …)")
        used: dict[int, str] = {}
        for name, value in ids.items():
            if name == "tpdo_ai_high" and len(self.ai_subindices) <= 4:
                continue
            if value in used:
                raise ValueError(f"COB-ID 0x{value:03X} is used twice: {used[value]} and {name}")
            used[value] = name
        return self

    def _predefined(self, name: str) -> int:
        n = self.node_id
        return {
            "sync": cia401.SYNC_COB_ID,
            "tpdo_ai": cia401.TPDO_BASE[1] + n,
            "tpdo_ai_high": cia401.TPDO_BASE[2] + n,
            "rpdo_do": cia401.RPDO_BASE[0] + n,
            "rpdo_ao": cia401.RPDO_BASE[1] + n,
        }[name]

    def can_ids(self) -> dict[str, int]:
        """Every CAN id of the path, resolved (predefined connection set where not configured)."""
        c = self.cob_ids
        n = self.node_id
        return {
            "nmt": cia401.NMT_COB_ID,
            "sync": c.sync,
            "emcy": cia401.EMCY_BASE + n,
            "tpdo_ai": c.tpdo_ai if c.tpdo_ai is not None else self._predefined("tpdo_ai"),
            "tpdo_ai_high": c.tpdo_ai_high if c.tpdo_ai_high is not None else self._predefined("tpdo_ai_high"),
            "rpdo_do": c.rpdo_do if c.rpdo_do is not None else self._predefined("rpdo_do"),
            "rpdo_ao": c.rpdo_ao if c.rpdo_ao is not None else self._predefined("rpdo_ao"),
            "sdo_request": cia401.SDO_SERVER_RX_BASE + n,
            "sdo_response": cia401.SDO_SERVER_TX_BASE + n,
            "bridge_heartbeat": cia401.HEARTBEAT_BASE + n,
            "daemon_heartbeat": cia401.HEARTBEAT_BASE + self.host_node_id,
        }

    @property
    def n_analog_inputs(self) -> int:
        return len(self.ai_subindices)

    @property
    def n_analog_outputs(self) -> int:
        return len(self.ao_subindices)

    def tpdo_groups(self) -> list[tuple[int, int, tuple[int, ...]]]:
        """``(tpdo number 0-based, COB-ID, 6401h subs)`` of the TPDOs carrying the inputs (4 per PDO)."""
        ids = self.can_ids()
        subs = self.ai_subindices
        groups = [(1, ids["tpdo_ai"], subs[:4])]
        if len(subs) > 4:
            groups.append((2, ids["tpdo_ai_high"], subs[4:]))
        return groups
