"""Emulators of the DAQ devices the drivers talk to, each with the simulated rig behind it.

- :mod:`sepa.drivers.emulators.ad512`: the AD512-like card on a pseudo-terminal
  (:mod:`~sepa.drivers.emulators.ad512_device` is the card's logic, without the port);
- :mod:`sepa.drivers.emulators.canbridge`: a CiA 401 CAN I/O bridge on a python-can bus.

They are apart from the drivers so that a driver never imports the device it talks to: only
`sepa emulate`, an in-process bridge (``daq.emulate_bridge``) and the tests import them.
"""
