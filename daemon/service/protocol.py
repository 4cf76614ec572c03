"""The control socket's protocol: one JSON object per line each way, validated by pydantic.

Request (one line, at most ``service.request_max_bytes`` bytes before the newline)::

    {"op": "status"}
    {"op": "arm"} | {"op": "disarm"} | {"op": "reset"} | {"op": "hold"} | {"op": "stop"}
    {"op": "estop", "reason": "..."}                       # reason optional
    {"op": "goto", "q_rad": [A, B], "time_s": T}           # or "tip_m": [X, Y]; time_s optional
    {"op": "track", "set": ["trajectory.KEY=VALUE", ...], "from_here": false}
    {"op": "switch", "controller": "pid", "set": ["controller.KEY=VALUE", ...]}

Every request may carry ``"id"`` (an int or a string of at most 64 characters), echoed in its
response. Unknown keys are refused; numbers must be finite.

Response (one line)::

    {"ok": true,  "op": "goto", "id": ..., "state": "tracking", "message": "...", "data": {...}}
    {"ok": false, "op": "goto", "id": ..., "state": "disarmed", "error": "refused", "message": "why"}

``error`` codes: ``malformed`` (not a JSON object, not UTF-8), ``too_large``, ``unknown_op``,
``invalid`` (a field or a --set key/value is wrong), ``unauthorized``, ``refused`` (not in this
state, or the motion fails validation), ``busy``, ``timeout`` (planning or the loop did not finish
in time: not executed), ``cancelled`` (a later hold, estop, disarm, stop, reset or motion came while
it was being planned: not executed), ``unavailable`` (the daemon is stopping), ``internal``. The CLI exits 2 for
``malformed``/``unknown_op``/``invalid`` and 1 for the others.
"""

from __future__ import annotations

import json
import math
from typing import Annotated, Any, Literal, Union

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError, model_validator

from sepa.service.client import USAGE_ERRORS  # noqa: F401 - the error codes of bad usage, defined with the client

Finite = Annotated[float, Field(allow_inf_nan=False)]
RequestId = Union[int, Annotated[str, Field(max_length=64)]]
Override = Annotated[str, Field(min_length=3, max_length=1024)]


class _Request(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    id: RequestId | None = None


class StatusRequest(_Request):
    op: Literal["status"]


class ArmRequest(_Request):
    op: Literal["arm"]


class DisarmRequest(_Request):
    op: Literal["disarm"]


class ResetRequest(_Request):
    op: Literal["reset"]


class HoldRequest(_Request):
    op: Literal["hold"]


class StopRequest(_Request):
    op: Literal["stop"]


class EstopRequest(_Request):
    op: Literal["estop"]
    reason: Annotated[str, Field(max_length=200)] = ""


class GotoRequest(_Request):
    """Move to joint angles ``q_rad`` (rad) or to the tip position ``tip_m`` (m, via the inverse
    kinematics on ``service.ik_branch``) in ``time_s`` (s; default the shortest within the limits)."""

    op: Literal["goto"]
    q_rad: tuple[Finite, Finite] | None = None
    tip_m: tuple[Finite, Finite] | None = None
    time_s: Annotated[float, Field(gt=0, le=3600, allow_inf_nan=False)] | None = None

    @model_validator(mode="after")
    def _one_target(self) -> "GotoRequest":
        if (self.q_rad is None) == (self.tip_m is None):
            raise ValueError("goto needs exactly one of q_rad or tip_m")
        return self


class TrackRequest(_Request):
    """Track the configured reference, changed by ``set`` (``trajectory.KEY=VALUE``); after a
    planned approach to its start, or at once from where the arm is (``from_here``)."""

    op: Literal["track"]
    set: Annotated[list[Override], Field(max_length=32)] = Field(default_factory=list)
    from_here: bool = False


class SwitchRequest(_Request):
    """Switch to the law ``controller`` (its gains changed by ``set``: ``controller.KEY=VALUE``)."""

    op: Literal["switch"]
    controller: Annotated[str, Field(min_length=1, max_length=64)]
    set: Annotated[list[Override], Field(max_length=32)] = Field(default_factory=list)


Request = Annotated[
    Union[
        StatusRequest,
        ArmRequest,
        DisarmRequest,
        ResetRequest,
        HoldRequest,
        StopRequest,
        EstopRequest,
        GotoRequest,
        TrackRequest,
        SwitchRequest,
    ],
    Field(discriminator="op"),
]
REQUEST_ADAPTER: TypeAdapter = TypeAdapter(Request)
OPS = ("status", "arm", "disarm", "reset", "hold", "stop", "estop", "goto", "track", "switch")


class Response(BaseModel):
    model_config = ConfigDict(extra="forbid")

    ok: bool
    op: str | None = None
    id: RequestId | None = None
    state: str | None = None
    error: str | None = None
    message: str = ""
    data: dict[str, Any] | None = None

    def line(self) -> bytes:
        return encode_line(self.model_dump(exclude_none=True))


class RequestError(Exception):
    """A request line that cannot be served: ``code`` (an error code above) and a message."""

    def __init__(self, code: str, message: str, op: str | None = None, request_id=None):
        super().__init__(message)
        self.code = code
        self.message = message
        self.op = op
        self.request_id = request_id


def encode_line(obj: dict) -> bytes:
    """One JSON line; non-finite numbers (a NaN sensor reading in a status) become null."""
    try:
        text = json.dumps(obj, separators=(",", ":"), allow_nan=False, default=str)
    except ValueError:
        text = json.dumps(_finite_only(obj), separators=(",", ":"), allow_nan=False, default=str)
    return (text + "\n").encode()


def _finite_only(obj):
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite_only(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite_only(v) for v in obj]
    return obj


def parse_request(line: bytes, max_bytes: int):
    """One request line (newline stripped) → a validated request model, or RequestError."""
    if len(line) > max_bytes:
        raise RequestError("too_large", f"request of {len(line)} bytes exceeds the limit of {max_bytes} bytes")
    try:
        text = line.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise RequestError("malformed", f"request is not UTF-8 text (byte {exc.start})") from None
    try:
        raw = json.loads(text)
    except (ValueError, RecursionError) as exc:
        raise RequestError("malformed", f"request is not JSON: {str(exc)[:120]}") from None
    if not isinstance(raw, dict):
        raise RequestError("malformed", f"request must be a JSON object, got {type(raw).__name__}")
    op = raw.get("op")
    rid = raw.get("id") if isinstance(raw.get("id"), (int, str)) and not isinstance(raw.get("id"), bool) else None
    if isinstance(rid, str) and len(rid) > 64:
        rid = None
    if "op" not in raw:
        raise RequestError("malformed", f"request has no \"op\" (one of {', '.join(OPS)})", None, rid)
    if not isinstance(op, str) or op not in OPS:
        shown = op if isinstance(op, str) and len(op) <= 40 else type(op).__name__
        raise RequestError("unknown_op", f"unknown op {shown!r}: expected one of {', '.join(OPS)}", None, rid)
    try:
        return REQUEST_ADAPTER.validate_json(text, strict=True)
    except ValidationError as exc:
        raise RequestError("invalid", describe_validation_error(exc, op), op, rid) from None
    except (ValueError, RecursionError) as exc:
        raise RequestError("invalid", f"{op}: {str(exc)[:200]}", op, rid) from None


def describe_validation_error(exc: ValidationError, op: str) -> str:
    parts = []
    for err in exc.errors()[:4]:
        loc = [str(p) for p in err["loc"]]
        if loc and loc[0] == op:
            loc = loc[1:]
        msg = err["msg"].removeprefix("Value error, ")
        if err["type"] == "extra_forbidden":
            msg = "unknown key"
        parts.append(f"{'.'.join(loc)}: {msg}" if loc else msg)
    return f"{op}: " + "; ".join(parts)


# --- which command in which state (the server checks early, the loop checks again) -----------
#: op -> states it is accepted in (None: any state)
COMMAND_STATES: dict[str, frozenset[str] | None] = {
    "arm": frozenset({"disarmed"}),
    "disarm": frozenset({"idle", "tracking"}),
    "reset": frozenset({"faulted"}),
    "hold": frozenset({"idle", "tracking"}),
    "goto": frozenset({"idle", "tracking"}),
    "track": frozenset({"idle", "tracking"}),
    "switch": frozenset({"disarmed", "idle", "tracking"}),
    "estop": None,
    "stop": None,
    "status": None,
}

_HINT = {
    "arm": "arm only from disarmed{extra}",
    "disarm": "the drives are not armed",
    "reset": "reset clears a latched fault; there is none",
    "hold": "the arm is not armed: arm it first",
    "goto": "moving commands need the arm armed (idle or tracking): arm it first",
    "track": "moving commands need the arm armed (idle or tracking): arm it first",
    "switch": "switch a controller only while disarmed, idle or tracking",
}


def why_not(op: str, state: str, disarming: bool = False) -> str | None:
    """None when ``op`` may run in ``state``; else the reason it is refused."""
    if state in ("stopping", "stopped", "completed") and op not in ("status", "estop"):
        return f"{op} refused: the daemon is {state}"
    if disarming and op in ("hold", "goto", "track", "disarm", "arm"):
        return f"{op} refused: a disarm is ramping the torque down"
    allowed = COMMAND_STATES.get(op)
    if allowed is None or state in allowed:
        return None
    extra = ""
    if op == "arm" and state == "faulted":
        extra = " (reset the fault first)"
    elif op == "arm" and state in ("idle", "tracking"):
        extra = " (already armed)"
    elif op in ("goto", "track", "hold") and state == "faulted":
        return f"{op} refused: the daemon is faulted (latched): reset, then arm"
    return f"{op} refused: the daemon is {state}; " + _HINT[op].format(extra=extra)
