"""Configuration: TOML files (or the embedded default) + ``--set KEY=VALUE`` overrides → validated model.

Every section is a pydantic model owned by the module that uses it; this module composes them,
checks what spans sections, and turns validation errors into messages that name the key::

    config/default.toml: controller.computed_torque.ki: kv·kp must exceed ki (joint 1: ...)

``--set`` takes a dotted key; the value is read as a TOML value, or as a plain string when it
is not one (``--set controller.name=pid``, ``--set 'trajectory.targets_rad=[[0.8, 2.2]]'``).
"""

from __future__ import annotations

import difflib
import json
import math
import re
import tomllib
import typing
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from sepa import CONFIG_SCHEMA_VERSION
from sepa.controllers.params import ControllerParams
from sepa.drivers.ad512.params import CARD_N_AI as AD512_N_AI
from sepa.drivers.ad512.params import Ad512Params
from sepa.drivers.canbridge.params import CanBridgeParams
from sepa.drivers.sim.faults import N_ANALOG_INPUTS as SIM_N_AI
from sepa.drivers.sim.params import SimParams
from sepa.errors import SepaError, UsageError
from sepa.guards import GuardParams, Guards, LimitParams
from sepa.live.params import LiveParams
from sepa.output_stage import OutputParams, OutputStage
from sepa.recorder.params import RecorderParams
from sepa.robots import CoefficientModelParams, RobotModel, RobotParams
from sepa.service.params import ServiceParams
from sepa.signals import SignalConditioner, SignalParams
from sepa.trajectories import TrajectoryParams

DEFAULT_CONFIG_NAME = "default.toml"

#: Upper bounds that keep a value's meaning (see the field descriptions).
MAX_DURATION_S = 86400.0  # a `sepa run` task: one day
MAX_STOP_RAMP_S = 2.0  # the controlled stop's torque ramp
MAX_IO_TIMEOUT_S = 1.0  # one driver read or write
MAX_CPU_INDEX = 1023  # CPU_SETSIZE − 1
MAX_COEFFICIENT = 1e6  # [controller.model.coefficients] values: kg·m², N·m, N·m·s/rad
#: A configuration file is text of at most this size, bytes.
MAX_CONFIG_BYTES = 1 << 20
#: Tables and arrays nest at most this deep (the deepest real key, sim.faults[i].x, is 3).
MAX_NESTING = 16
#: TOML integers are 64-bit signed.
_INT64 = (-(1 << 63), (1 << 63) - 1)


class EstimateParams(BaseModel):
    """Config section ``[controller.model]``: the controller's model *estimate* of the robot.

    ``form``:
      - ``"nominal"``: the nominal model of ``[robot]`` (its design or identified values), built as
        a separate object — the simulator adds what no controller knows (rotor inertia, its own
        stick–slip friction, amplifier limits, noise).
      - ``"physical"``: the same kind as ``[robot]`` with its own physical parameters
        (mass_kg, half_length_m, payload_kg, motor_mass_kg, cells, orientation, balanced).
      - ``"coefficients"``: a11, a22, a12, b (kg·m²), gravity_nm, coulomb_nm, viscous_nms
        (docs/domain/robots.md#the-common-form-of-every-model), e.g. the deliberately wrong model a11=2.1587, a22=1.82, a12=b=0.7.
    ``friction``: whether the estimate carries a friction term F̂ (for ``nominal`` on the rig, the
    identified f and b; set false for "no friction model", as in the robust-law experiments).
    """

    model_config = ConfigDict(extra="forbid")

    form: Literal["nominal", "physical", "coefficients"] = "nominal"
    friction: bool = Field(True, description="include the friction estimate F̂ (nominal/physical forms)")
    physical: dict[str, Any] = Field(default_factory=dict, description="physical form: RobotParams fields except kind")
    coefficients: CoefficientModelParams | None = Field(
        None, description="coefficient form (docs/domain/robots.md#the-common-form-of-every-model)"
    )

    @field_validator("coefficients", mode="before")
    @classmethod
    def _coefficients_in_range(cls, value: Any) -> Any:
        # before CoefficientModelParams' own checks, whose products overflow for values near 1e308
        if isinstance(value, dict):
            for key, v in value.items():
                for x in v if isinstance(v, (list, tuple)) else [v]:
                    if isinstance(x, (int, float)) and not isinstance(x, bool) and abs(x) > MAX_COEFFICIENT:
                        raise ValueError(
                            f"{key}: |{x:g}| exceeds {MAX_COEFFICIENT:g} "
                            "(kg·m², N·m or N·m·s/rad: no rig is that large)"
                        )
        return value

    @model_validator(mode="after")
    def _form_has_its_data(self) -> "EstimateParams":
        if self.form == "coefficients" and self.coefficients is None:
            raise ValueError("form = 'coefficients' needs [controller.model.coefficients] with a11, a22, a12")
        if self.form != "coefficients" and self.coefficients is not None:
            raise ValueError(f"coefficients are given but form = {self.form!r}: set form = 'coefficients'")
        if self.form != "physical" and self.physical:
            raise ValueError(f"physical parameters are given but form = {self.form!r}: set form = 'physical'")
        return self

    def build(self, robot: RobotParams) -> RobotModel:
        """A new model object: the estimate. Never the simulator's plant object."""
        if self.form == "nominal":
            model = robot.build()
        elif self.form == "physical":
            model = RobotParams(kind=robot.kind, motor_c_sign=robot.motor_c_sign, **self.physical).build()
        else:
            assert self.coefficients is not None
            return self.coefficients.build(like=robot.build())
        return model if self.friction else model.without_friction()


class ControllerSection(ControllerParams):
    """Config section ``[controller]``: the law's name, every law's gains, and the model estimate."""

    model: EstimateParams = Field(default_factory=EstimateParams, description="the controller's model estimate")


class DaqParams(BaseModel):
    """Config section ``[daq]``: which DAQ backend, and its link settings."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    backend: Literal["sim", "ad512", "canbridge"] = Field("sim", description="DAQ backend by name")
    port: str | None = Field(None, description="ad512: serial device path (e.g. /dev/ttyUSB0)")
    interface: str = Field("virtual", description="canbridge: python-can interface name")
    channel: str = Field("sepa0", description="canbridge: python-can channel")
    emulate_bridge: bool = Field(False, description="canbridge: run the bridge emulator in-process on the virtual bus")
    read_timeout_s: float = Field(
        0.02,
        gt=0,
        le=MAX_IO_TIMEOUT_S,
        description=f"driver read timeout, s (≤ {MAX_IO_TIMEOUT_S:g} s: a "
        "longer wait is a stall the timing guard must see, not a slow read)",
    )
    write_timeout_s: float = Field(
        0.02, gt=0, le=MAX_IO_TIMEOUT_S, description=f"driver write timeout, s (≤ {MAX_IO_TIMEOUT_S:g} s)"
    )
    ad512: Ad512Params = Field(default_factory=Ad512Params, description="ad512: link, watchdog and channel settings")
    canbridge: CanBridgeParams = Field(default_factory=CanBridgeParams, description="canbridge: CiA 401 node settings")


class RealtimeParams(BaseModel):
    """Config section ``[loop.realtime]``: scheduling of the control thread (real-time runs only)."""

    model_config = ConfigDict(extra="forbid")

    fifo_priority: int | None = Field(
        80, ge=0, le=99, description="SCHED_FIFO priority of the control thread; 0 (or --set …=null) = SCHED_OTHER"
    )
    lock_memory: bool = Field(True, description="mlockall() so page faults cannot stall the loop")
    cpus: list[Annotated[int, Field(ge=0, le=MAX_CPU_INDEX)]] | None = Field(
        None,
        min_length=1,
        max_length=MAX_CPU_INDEX + 1,
        description=f"pin the control thread to these CPUs (indices 0…{MAX_CPU_INDEX}); None = no pinning",
    )


class LoopParams(BaseModel):
    """Config section ``[loop]``: the fixed-rate executive. Every value is finite and bounded."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    rate_hz: float = Field(1000.0, ge=1.0, le=20000.0, description="control rate, Hz (1…20000)")
    duration_s: float = Field(
        10.0,
        gt=0,
        le=MAX_DURATION_S,
        description=f"length of a `sepa run` task, s (at most {MAX_DURATION_S:g} s, one day)",
    )
    stop_ramp_s: float = Field(
        0.2,
        ge=0,
        le=MAX_STOP_RAMP_S,
        description=f"controlled stop: torque ramped to zero over this time, s (integrals frozen meanwhile); "
        f"0…{MAX_STOP_RAMP_S:g} s: a stop must end well within systemd's TimeoutStopSec (15 s), or the "
        "daemon is killed and the log cut",
    )
    realtime: RealtimeParams = Field(default_factory=RealtimeParams)


class SepaConfig(BaseModel):
    """A whole configuration. ``schema_version`` must match this sepa's CONFIG_SCHEMA_VERSION."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    schema_version: int = Field(description="configuration layout version")
    description: str = ""
    robot: RobotParams = Field(default_factory=RobotParams)
    daq: DaqParams = Field(default_factory=DaqParams)
    sim: SimParams = Field(default_factory=SimParams)
    signals: SignalParams = Field(default_factory=SignalParams)
    controller: ControllerSection = Field(default_factory=ControllerSection)
    trajectory: TrajectoryParams = Field(
        default_factory=lambda: TrajectoryParams(kind="sine"),
        description="the task's reference; default the medium sine",
    )
    limits: LimitParams = Field(default_factory=LimitParams)
    guards: GuardParams = Field(default_factory=GuardParams)
    output: OutputParams = Field(default_factory=OutputParams)
    loop: LoopParams = Field(default_factory=LoopParams)
    recorder: RecorderParams = Field(default_factory=RecorderParams)
    service: ServiceParams = Field(default_factory=ServiceParams)
    live: LiveParams = Field(
        default_factory=LiveParams, description="live telemetry (Foxglove WebSocket, read-only); off by default"
    )

    @model_validator(mode="after")
    def _cross_section(self) -> "SepaConfig":
        if self.schema_version != CONFIG_SCHEMA_VERSION:
            raise ValueError(
                f"schema_version {self.schema_version} is not supported (this sepa reads {CONFIG_SCHEMA_VERSION})"
            )
        n_motors = self.robot.build().n_motors
        if len(self.output.channels) != n_motors:
            raise ValueError(
                f"output.channels: {len(self.output.channels)} given, robot {self.robot.kind!r} has {n_motors} motors"
            )
        if self.daq.backend == "ad512":
            try:
                self.daq.ad512.check_rate(self.loop.rate_hz)
            except ValueError as exc:
                raise ValueError(f"loop.rate_hz: {exc}") from None
        n_inputs = self.analog_inputs()
        needed = max(*self.signals.pot_channels, *self.signals.tach_channels)
        if needed >= n_inputs:
            raise ValueError(
                f"signals.pot_channels {list(self.signals.pot_channels)} / tach_channels {list(self.signals.tach_channels)}: "
                f"analog input {needed} does not exist, daq.backend {self.daq.backend!r} has inputs 0…{n_inputs - 1}"
            )
        for key, cycles in (
            ("signals.stale_cycles", self.signals.stale_cycles),
            ("signals.tach_check.persist_cycles", self.signals.tach_check.persist_cycles),
        ):
            if cycles > self.loop.rate_hz:
                raise ValueError(
                    f"{key}: {cycles} cycles is more than one second at loop.rate_hz = "
                    f"{self.loop.rate_hz:g}: the fault would be seen too late to mean anything"
                )
        nyquist = self.loop.rate_hz / 2.0
        if self.signals.tach_cutoff_hz >= nyquist:
            raise ValueError(
                f"signals.tach_cutoff_hz: {self.signals.tach_cutoff_hz} Hz is at or above half the sample rate "
                f"({nyquist:g} Hz at loop.rate_hz = {self.loop.rate_hz:g}): no discrete filter can be designed there"
            )
        return self

    def analog_inputs(self) -> int:
        """Number of analog inputs of the configured DAQ backend."""
        if self.daq.backend == "ad512":
            return AD512_N_AI
        if self.daq.backend == "canbridge":
            return self.daq.canbridge.n_analog_inputs
        return SIM_N_AI

    def estimate(self) -> RobotModel:
        """The controller's model estimate (a new object on every call)."""
        return self.controller.model.build(self.robot)

    def plant_model(self) -> RobotModel:
        """The simulated plant's true rigid-body model (a new object; friction is the simulator's)."""
        return self.robot.build()


@dataclass
class LoadedConfig:
    config: SepaConfig
    source: str  # file path, or "<embedded default>"
    text: str  # the file's text (the log's attachment)
    overrides: list[str]


def embedded_default_text() -> str:
    return resources.files("sepa").joinpath("data", DEFAULT_CONFIG_NAME).read_text()


def parse_override(item: str) -> tuple[list[str], Any]:
    """``a.b.c=VALUE`` → (['a', 'b', 'c'], value). VALUE as TOML, else as a plain string."""
    if "=" not in item:
        raise UsageError(f"--set {item!r}: expected KEY=VALUE")
    key, raw = item.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise UsageError(f"--set {item!r}: {key!r} is not a dotted key")
    if raw.strip() == "null":  # TOML has no null: this sets an optional key back to "unset"
        return key.split("."), None
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    except RecursionError:
        raise UsageError(f"--set {key}: value nested too deeply (at most {MAX_NESTING} levels)") from None
    return key.split("."), value


def apply_override(data: dict, path: list[str], value: Any) -> None:
    node = data
    for depth, part in enumerate(path[:-1]):
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise UsageError(f"--set {'.'.join(path)}: {'.'.join(path[: depth + 1])} is a value, not a section")
        node = child
    node[path[-1]] = value


def format_validation_error(exc: ValidationError, source: str, root: type[BaseModel] | None = None) -> str:
    """One line per error, ``SOURCE: dotted.key: message``; a range error quotes the field's
    description (units and range) when ``root``, the model validated, is given."""
    lines = []
    errors = exc.errors()
    if len(errors) > 1:  # a list given to a one-or-many union: the one-item branch's complaint is noise
        errors = [e for e in errors if e["type"] != "union_tag_not_found"] or errors
    for err in errors:
        loc = ".".join(str(p) for p in err["loc"] if not _is_internal_loc(p)) or "(top level)"
        msg = err["msg"].removeprefix("Value error, ")
        if err["type"] == "extra_forbidden":
            msg = "unknown key"
            if root is not None:
                near = nearest_keys(tuple(err["loc"]), root)
                if near:
                    msg += f" (did you mean {' or '.join(near)}?)"
        elif err["type"] == "missing":
            msg = "required key is missing"
        if root is not None and err["type"] in _RANGE_ERRORS:
            desc = field_description(tuple(err["loc"]), root)
            if desc:
                msg = f"{msg} ({desc})"
        if _names_its_key(msg, loc):  # a cross-field check that already says which key
            lines.append(f"{source}: {msg}")
        else:
            lines.append(f"{source}: {loc}: {msg}")
    return "\n".join(lines)


#: pydantic error types of a value outside its range: the refusal then quotes the field's description
#: (its units and range), so check-config shows what would be accepted.
_RANGE_ERRORS = {"greater_than", "greater_than_equal", "less_than", "less_than_equal", "finite_number"}


def _models_in(annotation) -> list[type[BaseModel]]:
    """The pydantic models inside a field's annotation (Optional, list, tuple, unions, Annotated)."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return [annotation]
    return [m for arg in typing.get_args(annotation) for m in _models_in(arg)]


def field_description(loc: tuple, root: type[BaseModel]) -> str | None:
    """The description of the field at an error location ``loc`` under ``root``, if there is one."""
    models, desc = [root], None
    for part in loc:
        if not isinstance(part, str):
            continue  # a list index
        owner = next((m for m in models if part in m.model_fields), None)
        if owner is None:
            if models and all(part not in m.model_fields for m in models) and "[" not in part:
                desc = None  # a union tag or a key of a free-form table: keep looking below it
            continue
        info = owner.model_fields[part]
        desc, models = info.description, _models_in(info.annotation)
    return desc


def nearest_keys(loc: tuple, root: type[BaseModel], n: int = 2) -> list[str]:
    """The keys of the section holding ``loc`` (an unknown key's location) whose names are closest to
    its last part, for "did you mean" (empty when none is close)."""
    key = loc[-1] if loc and isinstance(loc[-1], str) else None
    if key is None:
        return []
    models = [root]
    for part in loc[:-1]:
        if not isinstance(part, str):
            continue
        owner = next((m for m in models if part in m.model_fields), None)
        if owner is not None:
            models = _models_in(owner.model_fields[part].annotation)
    names = sorted({name for m in models for name in m.model_fields})
    return difflib.get_close_matches(key, names, n=n, cutoff=0.6)


def _is_internal_loc(part) -> bool:
    """A location element that is pydantic's name of a union branch (``tuple[...]``,
    ``function-after[...]``), not a key of the file."""
    return isinstance(part, str) and "[" in part


def _names_its_key(msg: str, loc: str) -> bool:
    """True if ``msg`` starts with the full key it is about (``signals.rail_v ...`` at loc ``signals``)."""
    head = msg.split(" ", 1)[0].rstrip(":")
    if loc == "(top level)":
        return "." in head and head.split(".", 1)[0].isidentifier()
    return head.startswith((f"{loc}.", f"{loc}["))


#: (section path, key) pairs whose value decides which other keys of the section apply: changing it
#: with --set starts the section afresh (a sine's omega_rad_s does not apply to steps).
SECTION_DISCRIMINATORS = ((("trajectory",), "kind"), (("controller", "model"), "form"))


def _restart_section_if_redefined(data: dict, section: tuple[str, ...], key: str, parsed) -> None:
    new = [v for k, v in parsed if tuple(k) == (*section, key)]
    node = data
    for part in section[:-1]:
        node = node.get(part)
        if not isinstance(node, dict):
            return
    old = node.get(section[-1])
    if new and isinstance(old, dict) and old.get(key) != new[-1]:
        node[section[-1]] = {}


def read_config_text(path: str | Path) -> str:
    """The text of a configuration file: at most MAX_CONFIG_BYTES of UTF-8. UsageError naming the file."""
    source = str(path)
    try:
        with open(path, "rb") as fh:
            raw = fh.read(MAX_CONFIG_BYTES + 1)  # bounded: /dev/zero or a huge file cannot fill memory
    except OSError as exc:
        raise UsageError(f"cannot read config {source}: {exc.strerror}") from None
    if len(raw) > MAX_CONFIG_BYTES:
        raise UsageError(f"{source}: larger than {MAX_CONFIG_BYTES} bytes: not a configuration file")
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw.count(b"\n", 0, exc.start) + 1
        raise UsageError(
            f"{source}: not UTF-8 text (byte {raw[exc.start]:#04x} at offset {exc.start}, line {line}): "
            "TOML files are UTF-8"
        ) from None


def _parse_toml(text: str, what: str) -> dict:
    """tomllib.loads with its two failures as UsageError naming ``what``."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise UsageError(f"{what}: not valid TOML: {exc}") from None
    except RecursionError:  # tomllib recurses once per nesting level
        raise UsageError(f"{what}: arrays or tables nested too deeply (at most {MAX_NESTING} levels)") from None


def check_values(data: Any, source: str) -> None:
    """Refuse, naming the key, what no field may hold: a non-finite float (inf, nan), an integer
    outside TOML's 64 bits, or nesting deeper than MAX_NESTING. Iterative, so any depth is safe."""
    stack: list[tuple[str, Any, int]] = [("", data, 0)]
    while stack:
        key, value, depth = stack.pop()
        where = key or "(top level)"
        if depth > MAX_NESTING:
            raise UsageError(f"{source}: {where}: arrays or tables nested deeper than {MAX_NESTING} levels")
        if isinstance(value, dict):
            stack.extend((f"{key}.{k}" if key else str(k), v, depth + 1) for k, v in value.items())
        elif isinstance(value, list):
            stack.extend((f"{key}.{i}", v, depth + 1) for i, v in enumerate(value))
        elif isinstance(value, float) and not math.isfinite(value):
            raise UsageError(f"{source}: {where}: must be a finite number, got {value}")
        elif isinstance(value, int) and not isinstance(value, bool) and not _INT64[0] <= value <= _INT64[1]:
            raise UsageError(f"{source}: {where}: integer {value} is outside the 64-bit range")


def check_buildable(cfg: SepaConfig, source: str) -> None:
    """Build, once, every part `sepa run` builds from the configuration before anything moves (model
    estimate, output stage, planning limits, reference, controller, filters, guards, the simulator),
    so a configuration that check-config accepts is one `sepa run` can start. UsageError naming the
    section on failure. The reference is not validated against the limits here: that depends on the
    run's duration (`sepa run --duration`) and is the run's own refusal ("refused before motion")."""
    from sepa.controllers import create_controller  # lazy: these modules import this one
    from sepa.drivers.base import DriverError
    from sepa.drivers.registry import create_driver
    from sepa.run import trajectory_limits
    from sepa.trajectories import build_trajectory

    def fail(section: str, exc: Exception | str):
        if isinstance(exc, ValidationError):
            msg = "; ".join(
                f"{'.'.join(str(p) for p in e['loc'])}: {e['msg'].removeprefix('Value error, ')}".lstrip(": ")
                for e in exc.errors()
            )
        else:
            msg = str(exc)
        if msg.startswith((f"{section}.", f"{section}:", f"{section} ")):  # already names its key
            raise UsageError(f"{source}: {msg}") from None
        node = cfg
        for part in section.split("."):
            node = getattr(node, part, None)
        head = re.match(r"[a-z_0-9]+", msg)
        if head and isinstance(node, BaseModel) and head.group() in type(node).model_fields:
            raise UsageError(f"{source}: {section}.{msg}") from None  # "qd_max_rad_s[0] ..." -> limits.qd_max_rad_s[0]
        raise UsageError(f"{source}: {section}: {msg}") from None

    rate = cfg.loop.rate_hz
    try:
        estimate = cfg.estimate()
    except (ValueError, TypeError, ArithmeticError) as exc:  # ModelError, ValidationError, overflow
        fail("controller.model", exc)
    try:
        output = OutputStage(cfg.output, estimate)
    except (ValueError, ArithmeticError) as exc:
        fail("output", exc)
    try:
        trajectory_limits(cfg, output)
    except (ValueError, ArithmeticError) as exc:
        fail("limits", exc)
    try:
        build_trajectory(cfg.trajectory)
    except (ValueError, ArithmeticError, SepaError) as exc:
        fail("trajectory", exc)
    try:
        create_controller(cfg.controller.name, cfg.controller, estimate, rate)
    except (ValueError, ArithmeticError, SepaError) as exc:
        fail(f"controller.{cfg.controller.name.replace('-', '_')}", exc)
    try:
        SignalConditioner(cfg.signals, rate)
    except (ValueError, ArithmeticError, SepaError) as exc:
        fail("signals", exc)
    try:
        Guards(cfg.limits, cfg.guards, estimate.singularity_measure, rate)
    except (ValueError, ArithmeticError) as exc:
        fail("guards", exc)
    if cfg.daq.backend == "sim":  # the other backends open links when created
        try:
            create_driver("sim", daq=cfg.daq, sim=cfg.sim, plant=cfg.plant_model(), rate_hz=rate)
        except DriverError as exc:
            fail("sim", f"{exc.message} (the simulated plant is [robot] with [sim]'s truth)")
        except (ValueError, ArithmeticError) as exc:
            fail("sim", f"{exc} (the simulated plant is [robot] with [sim]'s truth)")


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> LoadedConfig:
    """Read, override and validate a configuration. Raises UsageError naming the key on failure."""
    overrides = list(overrides or [])
    if path is None:
        source, text = "<embedded default>", embedded_default_text()
    else:
        source, text = str(path), read_config_text(path)
    data = _parse_toml(text, source)
    parsed = [parse_override(item) for item in overrides]
    for section, discriminator in SECTION_DISCRIMINATORS:
        _restart_section_if_redefined(data, section, discriminator, parsed)
    for key, value in parsed:
        apply_override(data, key, value)
    try:
        check_values(data, source)
        try:
            config = SepaConfig.model_validate(data)
        except ValidationError as exc:
            raise UsageError(format_validation_error(exc, source, SepaConfig)) from None
        except ArithmeticError as exc:  # a validator's arithmetic overflowed (pydantic passes only ValueError on)
            raise UsageError(
                f"{source}: a value is too large to check ({exc}): see the ranges in the field descriptions"
            ) from None
        check_buildable(config, source)
    except UsageError as exc:
        if not overrides:
            raise
        raise UsageError(blame_overrides(str(exc), source, overrides, parsed)) from None
    return LoadedConfig(config=config, source=source, text=text, overrides=overrides)


def blame_overrides(message: str, source: str, overrides: list[str], parsed: list[tuple[list[str], Any]]) -> str:
    """``message`` (lines ``SOURCE: key...: why``) with each line about a key that a ``--set`` gave
    blamed on that option (``--set loop.rate_hz=abc: loop.rate_hz: ...``), not on the file or the
    embedded default, which never held that value."""
    out = []
    for line in message.split("\n"):
        head = line.removeprefix(f"{source}: ")
        key = re.match(r"[A-Za-z0-9_.\-]+", head) if head != line else None
        if key is not None:
            where = key.group().rstrip(".")
            for item, (path, _) in reversed(list(zip(overrides, parsed))):
                dotted = ".".join(path)
                if where == dotted or where.startswith(dotted + ".") or dotted.startswith(where + "."):
                    line = f"--set {item.strip()}: {head}"
                    break
                if re.search(rf"(?<![\w.]){re.escape(dotted)}(?![\w.])", head):  # a cross-check naming it
                    line = f"{source} with --set {item.strip()}: {head}"
                    break
        out.append(line)
    return "\n".join(out)


def resolved_json(config: SepaConfig) -> str:
    return json.dumps(config.model_dump(mode="json"), indent=2, sort_keys=False)
