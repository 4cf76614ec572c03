"""Offline design studies built on the robot models (shared/spec/studies.md).

- :mod:`daemon.studies.payload`: payload capacity of the SEPA normal / redundant / serial modes.
- :mod:`daemon.studies.redundancy`: redundant motor at the middle joint vs at the tip joint.
- :mod:`daemon.studies.balance`: counter mass and inertia of the statically balanced multi-cell robot.
- :mod:`daemon.studies.workspace`: reachable region and inertia growth vs number of cells.
- :mod:`daemon.studies.cli`: the ``sepa study`` command.

Nothing here runs in the control loop; the studies reuse daemon.robots' models.
"""
