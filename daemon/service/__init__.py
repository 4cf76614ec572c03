"""sepa as a service: a state machine driven through a Unix-domain control socket, under systemd.

Two processes (docs/service.md has the diagrams):

* the **daemon** (:mod:`.daemon_main`): the control loop on its main thread, driven between
  cycles by :class:`.supervisor.ServiceTask` (the state machine, command application, sd_notify);
  per cycle it publishes a small snapshot into shared memory and polls a command pipe without
  blocking (at most one command a cycle, taking effect at the next cycle boundary);
* the **control-socket server** (:mod:`.control_socket`), a separate process so that nothing it
  does can hold the control process's GIL: it accepts clients, checks their peer credentials,
  parses and validates requests (pydantic, size-limited), plans and validates every motion
  (:mod:`.planner`, the same validation as ``sepa.motion.validate_motion``), builds new controllers, and
  answers ``status`` from the shared snapshot, so the loop only ever receives small, checked,
  ready-to-use commands.

The two talk through :mod:`.link` (a seqlocked shared-memory block and two pipes of pickled
frames). :mod:`.protocol` is the socket's request/response schema; :mod:`.instance` resolves
paths, takes the single-instance locks and keeps the crash-detecting state file;
:mod:`.notify` speaks systemd's notify protocol. Keep this module free of imports.
"""
