"""`sepa doctor`: is this host ready for the real-time loop, and how late does the loop wake here?

- :mod:`sepa.doctor.checks`: the host's real-time setup (kernel, governor, SMT, isolation, IRQ
  affinity, cpu_dma_latency, RT throttling, limits, swap, serial latency timer, CAN link), each a
  pure function over a root directory (``/`` on the host, a fake tree in the tests).
- :mod:`sepa.doctor.cyclictest`: finding, running and parsing rt-tests' ``cyclictest``.
- :mod:`sepa.doctor.latency`: the daemon's own loop at the configured rate on the simulated
  backend, in real time, with its latency read back from the MCAP log; cyclictest after it.
- :mod:`sepa.doctor.report`: text, JSON and the log-scale histogram plot.
- :mod:`sepa.doctor.command`: the command line (``add_arguments`` and ``run``).
"""
