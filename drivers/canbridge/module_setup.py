"""What ``CanBridgeDriver.open()`` configures in a CiA 401 module, by SDO: read first, write only
what differs, and decide what to do with a module that lacks an optional object.

The module is asked before it is told. For each process-data object (PDO) the driver uses, the
COB-ID, the transmission type and the mapping are read; only what differs from the
configuration is written (a mapping by the CiA 301 procedure: PDO invalid, count 0, entries,
count, PDO valid). A module with a *fixed* (read-only) mapping that already holds what the
configuration needs is accepted untouched; one whose fixed mapping differs is refused with what
it holds, what the configuration needs and the key that would make them agree.

Optional objects (CiA 301/401), and the daemon's choice for each (docs/canbridge.md, "What a
module must, should and may offer"):

- 1016h consumer heartbeat: the module's only dead-man on the daemon. Missing → node guarding
  (100Ch guard time, 100Dh life time factor) is used instead when the module offers it (the
  driver then sends the guard requests from the control cycle and the module's guard answers
  are the bridge's liveness; 1017h is set to 0, as CiA 301 forbids both at once; the life time
  factor is 0 through open() and written by the first write(), so life guarding arms when the
  loop starts, as the heartbeat consumer does with the first heartbeat); with neither
  the module is refused: nothing would make it safe if the daemon died.
- 1029h error behaviour, 6206h/6207h digital-output error mode/value, 6443h/6444h analog-output
  error mode/value: they only choose *what* the outputs do on an error. Missing (or read-only
  with another value) → refused by default; accepted with
  ``daq.canbridge.accept_module_fault_defaults = true``, and then each is named in a warning
  (logged as a ``warning`` event) saying what is not configured.

Everything written is read back afterwards; a difference is ``DriverError('config')``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

from sepa.drivers.base import DriverConfigError, DriverError
from sepa.drivers.canbridge import cia401 as c
from sepa.drivers.canbridge.params import CanBridgeParams

DEAD_MAN_HEARTBEAT = "heartbeat consumer (1016h)"
DEAD_MAN_NODE_GUARDING = "node guarding (100Ch/100Dh)"


@dataclass
class ModuleSetup:
    """The outcome of :func:`configure_module`.

    written: every SDO download done, ``(index, sub, value, size, signed, meaning)``, in order;
    warnings: what was accepted but is not configured (one sentence each);
    dead_man: :data:`DEAD_MAN_HEARTBEAT` or :data:`DEAD_MAN_NODE_GUARDING`;
    guard_time_ms / life_time_factor: node guarding's settings (0 when the heartbeat is used; the
    factor is written by the driver's first write(), 100Dh is 0 until then);
    untouched: PDOs found already matching and left as they were (``"TPDO2"``, …).
    """

    written: list[tuple[int, int, int, int, bool, str]] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    dead_man: str = DEAD_MAN_HEARTBEAT
    guard_time_ms: int = 0
    life_time_factor: int = 0
    untouched: list[str] = field(default_factory=list)


class SdoAccess:
    """The three SDO operations configuration needs (bound to a driver's transfers).

    read(index, sub, signed) → value or None when the module has no such entry;
    write(index, sub, value, size, signed) → 0, or the SDO abort code that refused it.
    Both raise DriverError on a timeout or any other failure.
    """

    def __init__(self, read: Callable[[int, int, bool], int | None], write: Callable[[int, int, int, int, bool], int]):
        self.read = read
        self.write = write


def _mapping_text(entries: list[int]) -> str:
    if not entries:
        return "nothing"
    parts = []
    for e in entries:
        index, sub, bits = c.parse_map_entry(e)
        parts.append(f"{index:04X}h sub {sub} ({bits} bits)")
    return ", ".join(parts)


class _Configurator:
    def __init__(self, sdo: SdoAccess, params: CanBridgeParams, node: int):
        self.sdo = sdo
        self.p = params
        self.node = node
        self.out = ModuleSetup()

    def refuse(self, message: str) -> DriverError:
        return DriverConfigError(f"bridge node {self.node}: {message}")

    def write(self, index: int, sub: int, value: int, size: int, what: str, signed: bool = False) -> int:
        try:
            c.encode_value(value, size, signed)
        except ValueError as exc:
            raise self.refuse(f"{index:04X}h sub {sub} ({what}): {exc}") from None
        code = self.sdo.write(index, sub, value, size, signed)
        if code == 0:
            self.out.written.append((index, sub, value, size, signed, what))
        return code

    def must_write(
        self, index: int, sub: int, value: int, size: int, what: str, signed: bool = False, hint: str = ""
    ) -> None:
        code = self.write(index, sub, value, size, what, signed)
        if code:
            raise self.refuse(
                f"refused writing {_fmt(value)} to {index:04X}h sub {sub} ({what}): SDO abort "
                f"0x{code:08X} ({c.abort_message(code)}){hint}"
            )

    def ensure(self, index: int, sub: int, value: int, size: int, what: str, signed: bool = False) -> str:
        """Read, and write only if different: ``"ok"``, ``"missing"`` or ``"fixed"`` (the module
        holds another value and refused the write)."""
        now = self.sdo.read(index, sub, signed)
        if now is None:
            return "missing"
        if now == value:
            return "ok"
        return "fixed" if self.write(index, sub, value, size, what, signed) else "ok"

    # --- PDOs ---------------------------------------------------------------------------------
    def pdo(
        self,
        kind: str,
        n: int,
        cob: int,
        tt_ok: tuple[int, ...],
        entries: list[int],
        cob_key: str,
        map_hint: Callable[[list[int]], str],
    ) -> None:
        """One PDO the driver uses: ``kind`` "TPDO"/"RPDO", ``n`` 0-based, ``cob`` its 11-bit id,
        ``tt_ok`` acceptable transmission types (the first is written if none matches)."""
        name = f"{kind}{n + 1}"
        comm = (c.OD_TPDO_COMM if kind == "TPDO" else c.OD_RPDO_COMM) + n
        mapping = (c.OD_TPDO_MAP if kind == "TPDO" else c.OD_RPDO_MAP) + n
        cur_cob = self.sdo.read(comm, 1, False)
        if cur_cob is None:
            raise self.refuse(
                f"has no {name} ({comm:04X}h sub 1 missing), which carries the "
                f"{'analog inputs' if kind == 'TPDO' else 'outputs'}"
            )
        cur_tt = self.sdo.read(comm, 2, False)
        count = self.sdo.read(mapping, 0, False)
        if count is None:
            raise self.refuse(f"has no {name} mapping ({mapping:04X}h sub 0 missing)")
        found = [self.sdo.read(mapping, k, False) or 0 for k in range(1, count + 1)]
        valid = not cur_cob & c.PDO_COB_INVALID
        cob_same = (cur_cob & 0x7FF) == cob
        map_same = found == entries
        tt_same = cur_tt in tt_ok
        if valid and cob_same and map_same and tt_same:
            self.out.untouched.append(name)
            return
        rtr = c.PDO_COB_NO_RTR if kind == "TPDO" else 0
        fixed_cob = (
            f": set daq.canbridge.cob_ids.{cob_key} = 0x{cur_cob & 0x7FF:03X} to use it as it is"
            if not cob_same
            else ""
        )
        if not map_same:
            if valid:
                code = self.write(comm, 1, cur_cob | c.PDO_COB_INVALID, 4, f"{name} COB-ID, invalid while remapped")
                if code:
                    raise self.refuse(
                        f"{name} maps {_mapping_text(found)}, the configuration needs "
                        f"{_mapping_text(entries)}, and its COB-ID {comm:04X}h sub 1 cannot be written "
                        f"(SDO abort 0x{code:08X}: {c.abort_message(code)}): a fixed mapping{map_hint(found)}"
                    )
            code = self.write(mapping, 0, 0, 1, f"{name} mapping disabled")
            if code:
                raise self.refuse(
                    f"{name} has a fixed mapping ({mapping:04X}h sub 0 refused: SDO abort 0x{code:08X}, "
                    f"{c.abort_message(code)}): it maps {_mapping_text(found)}, the configuration needs "
                    f"{_mapping_text(entries)}{map_hint(found)}"
                )
            for k, e in enumerate(entries, start=1):
                idx, s, bits = c.parse_map_entry(e)
                self.must_write(mapping, k, e, 4, f"{name} entry {k}: {idx:04X}h sub {s}, {bits} bits")
            self.must_write(mapping, 0, len(entries), 1, f"{name} mapping count")
            valid = False
        if not tt_same:
            code = self.write(comm, 2, tt_ok[0], 1, f"{name} transmission type {tt_ok[0]}")
            if (
                code
                and valid
                and not self.write(comm, 1, cur_cob | c.PDO_COB_INVALID, 4, f"{name} COB-ID, invalid while changed")
            ):
                valid = False  # some modules change a PDO's parameters only while it is invalid
                code = self.write(comm, 2, tt_ok[0], 1, f"{name} transmission type {tt_ok[0]}")
            if code:
                raise self.refuse(
                    f"{name} transmission type {comm:04X}h sub 2 is fixed at {cur_tt}, the driver needs "
                    f"{' or '.join(map(str, tt_ok))} (SDO abort 0x{code:08X}: {c.abort_message(code)})"
                )
        if not cob_same and valid:
            self.must_write(
                comm, 1, cur_cob | c.PDO_COB_INVALID, 4, f"{name} COB-ID, invalid while changed", hint=fixed_cob
            )
            valid = False
        if not valid:
            self.must_write(comm, 1, cob | rtr, 4, f"{name} COB-ID 0x{cob:03X}, valid", hint=fixed_cob)

    def disable_unused(self, kind: str, n: int) -> None:
        name = f"{kind}{n + 1}"
        comm = (c.OD_TPDO_COMM if kind == "TPDO" else c.OD_RPDO_COMM) + n
        cob = self.sdo.read(comm, 1, False)
        if cob is None or cob & c.PDO_COB_INVALID:
            return
        if self.write(comm, 1, cob | c.PDO_COB_INVALID, 4, f"{name} disabled (unused)"):
            self.out.warnings.append(
                f"bridge node {self.node}: {name} (COB-ID 0x{cob & 0x7FF:03X}) is not used but cannot "
                f"be disabled ({comm:04X}h sub 1 is read-only): its frames are ignored"
            )


def configure_module(sdo: SdoAccess, params: CanBridgeParams, node: int) -> ModuleSetup:
    """Configure a CiA 401 module in pre-operational for the driver (see the module doc).

    Raises DriverError('config') naming the object, what the module holds and what is needed.
    """
    k = _Configurator(sdo, params, node)
    p = params
    ids = p.can_ids()
    # SYNC consumer
    sync = ids["sync"]
    now = sdo.read(c.OD_COB_ID_SYNC, 0, False)
    if now is None:
        raise k.refuse("has no 1005h (COB-ID SYNC): it cannot sample on the daemon's SYNC")
    if now & 0x7FF != sync or now & 0x4000_0000:
        code = k.write(c.OD_COB_ID_SYNC, 0, sync, 4, "COB-ID SYNC (consumer)")
        if code:
            raise k.refuse(
                f"1005h (COB-ID SYNC) is fixed at 0x{now & 0x7FF:03X}, the configuration needs 0x{sync:03X}: "
                f"set daq.canbridge.cob_ids.sync = 0x{now & 0x7FF:03X}"
            )
    # PDOs
    groups = p.tpdo_groups()
    used = {n for n, _, _ in groups}
    for n in range(4):
        if n not in used:
            k.disable_unused("TPDO", n)

    def ai_hint(found: list[int]) -> str:
        subs = [s for idx, s, bits in map(c.parse_map_entry, found) if idx == c.OD_ANALOG_INPUT_16 and bits == 16]
        if subs and len(subs) == len(found):
            return f" (daq.canbridge.ai_subindices chooses the inputs: this PDO holds {subs})"
        return ""

    def ao_hint(found: list[int]) -> str:
        subs = [s for idx, s, bits in map(c.parse_map_entry, found) if idx == c.OD_ANALOG_OUTPUT_16 and bits == 16]
        if subs and len(subs) == len(found):
            return f": set daq.canbridge.ao_subindices = {subs}"
        return ""

    for n, cob, subs in groups:
        k.pdo(
            "TPDO",
            n,
            cob,
            (c.TT_SYNC_EVERY,),
            [c.map_entry(c.OD_ANALOG_INPUT_16, s, 16) for s in subs],
            "tpdo_ai" if n == 1 else "tpdo_ai_high",
            ai_hint,
        )
    k.pdo(
        "RPDO",
        0,
        ids["rpdo_do"],
        (c.TT_EVENT_PROFILE, c.TT_EVENT_MANUFACTURER),
        [c.map_entry(c.OD_DIGITAL_OUTPUT_8, 1, 8)],
        "rpdo_do",
        lambda found: "",
    )
    k.pdo(
        "RPDO",
        1,
        ids["rpdo_ao"],
        (c.TT_EVENT_PROFILE, c.TT_EVENT_MANUFACTURER),
        [c.map_entry(c.OD_ANALOG_OUTPUT_16, s, 16) for s in p.ao_subindices],
        "rpdo_ao",
        ao_hint,
    )
    for n in (2, 3):
        k.disable_unused("RPDO", n)
    # what the outputs do on an error (optional objects: see the policy in the module doc)
    fault_objects = [
        (
            c.OD_ERROR_BEHAVIOR,
            1,
            c.ERROR_BEHAVIOR_PRE_OPERATIONAL,
            1,
            False,
            "error behaviour: pre-operational on a communication error",
            "the module's own reaction to a lost heartbeat or bus error (its NMT state) is its default",
        ),
        (
            c.OD_DO_ERROR_MODE_8,
            1,
            0xFF,
            1,
            False,
            "digital outputs take their error value on a device failure",
            "whether the digital outputs (drive enable) go to an error value is the module's default",
        ),
        (
            c.OD_DO_ERROR_VALUE_8,
            1,
            0x00,
            1,
            False,
            "digital-output error value: all low (drive enable low)",
            "the digital outputs' error value (drive enable) is the module's default",
        ),
    ]
    for s in p.ao_subindices:
        fault_objects.append(
            (
                c.OD_AO_ERROR_MODE,
                s,
                1,
                1,
                False,
                f"analog output {s} takes its error value on a device failure",
                f"whether analog output {s} goes to an error value is the module's default",
            )
        )
        fault_objects.append(
            (
                c.OD_AO_ERROR_VALUE,
                s,
                0,
                4,
                True,
                f"analog output {s} error value 0",
                f"analog output {s}'s error value is the module's default, not 0 V",
            )
        )
    problems = []
    for index, sub, value, size, signed, what, consequence in fault_objects:
        got = k.ensure(index, sub, value, size, what, signed)
        if got == "ok":
            continue
        state = "is missing" if got == "missing" else "is read-only with another value"
        problems.append(f"{index:04X}h sub {sub} ({what}) {state}")
        if p.accept_module_fault_defaults:
            k.out.warnings.append(
                f"bridge node {node}: {index:04X}h sub {sub} {state}: not configured, "
                f"{consequence} (daq.canbridge.accept_module_fault_defaults = true)"
            )
    if problems and not p.accept_module_fault_defaults:
        raise k.refuse(
            f"{'; '.join(problems)}. These choose what the outputs do on an error; set "
            f"daq.canbridge.accept_module_fault_defaults = true to accept the module's built-in behaviour "
            f"(docs/canbridge.md, \"What a module must, should and may offer\")"
        )
    # outputs 0
    k.must_write(c.OD_DIGITAL_OUTPUT_8, 1, 0, 1, "digital outputs low")
    for s in p.ao_subindices:
        k.must_write(c.OD_ANALOG_OUTPUT_16, s, 0, 2, f"analog output {s} = 0", signed=True)
    # liveness, both ways: heartbeats (1016h/1017h), or node guarding (100Ch/100Dh)
    producer = sdo.read(c.OD_PRODUCER_HEARTBEAT, 0, False)
    consumer = sdo.read(c.OD_CONSUMER_HEARTBEAT, 1, False)
    if consumer is not None:
        if producer is None:
            raise k.refuse(
                "has a heartbeat consumer (1016h) but no heartbeat producer (1017h): the daemon could not "
                "tell that the bridge is alive"
            )
        if producer != p.bridge_heartbeat_period_ms:
            k.must_write(
                c.OD_PRODUCER_HEARTBEAT, 0, p.bridge_heartbeat_period_ms, 2, "bridge heartbeat producer time, ms"
            )
        k.must_write(
            c.OD_CONSUMER_HEARTBEAT,
            1,
            c.consumer_heartbeat_entry(p.host_node_id, p.daemon_heartbeat_timeout_ms),
            4,
            f"heartbeat consumer: node {p.host_node_id}, {p.daemon_heartbeat_timeout_ms} ms",
        )
        return k.out
    guard = sdo.read(c.OD_GUARD_TIME, 0, False)
    life = sdo.read(c.OD_LIFE_TIME_FACTOR, 0, False)
    if guard is None or life is None:
        raise k.refuse(
            "offers neither a heartbeat consumer (1016h) nor node guarding (100Ch/100Dh): nothing would "
            "zero its outputs and drop drive enable if the daemon stopped; such a module cannot be used"
        )
    factor = max(2, min(255, p.daemon_heartbeat_timeout_ms // p.daemon_heartbeat_period_ms))
    if producer:
        k.must_write(c.OD_PRODUCER_HEARTBEAT, 0, 0, 2, "bridge heartbeat off (node guarding answers instead)")
    k.must_write(c.OD_GUARD_TIME, 0, p.daemon_heartbeat_period_ms, 2, "node guarding: guard time, ms")
    # life guarding stays off (factor 0) through open(): the driver writes the factor with its
    # first write(), as the heartbeat consumer arms with the first heartbeat from write()
    k.must_write(c.OD_LIFE_TIME_FACTOR, 0, 0, 1, "node guarding: life time factor 0 until the first write()")
    k.out.dead_man = DEAD_MAN_NODE_GUARDING
    k.out.guard_time_ms = p.daemon_heartbeat_period_ms
    k.out.life_time_factor = factor
    return k.out


def _fmt(value: int) -> str:
    return f"{value} (0x{value & 0xFFFF_FFFF:X})" if value > 9 or value < 0 else str(value)
