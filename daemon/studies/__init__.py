"""Offline design studies built on the robot models (docs/domain/studies.md).

- :mod:`sepa.studies.payload`: payload capacity of the SEPA normal / redundant / serial modes.
- :mod:`sepa.studies.redundancy`: redundant motor at the middle joint vs at the tip joint.
- :mod:`sepa.studies.balance`: counter mass and inertia of the statically balanced multi-cell robot.
- :mod:`sepa.studies.workspace`: reachable region and inertia growth vs number of cells.
- :mod:`sepa.cli.study`: the ``sepa study`` command.

Nothing here runs in the control loop; the studies reuse sepa.robots' models.
"""
