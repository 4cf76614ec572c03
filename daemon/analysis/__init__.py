"""Recorded-log analysis: metrics, reports, comparison, model validation, identification, export.

Modules (each one job):

- :mod:`.loading`   — which files make a run, reading them, the run's configuration
- :mod:`.metrics`   — the run summary's metrics and more, over any window (``sepa analyze``)
- :mod:`.plots`     — matplotlib figures (Agg canvas)
- :mod:`.report`    — self-contained HTML reports
- :mod:`.compare`   — several runs side by side (``sepa compare``)
- :mod:`.validate`  — a model held against a log (``sepa validate-model``)
- :mod:`.identify`  — least-squares friction and inertia scale (``sepa identify``)
- :mod:`.export`    — CSV of the cycle channel (``sepa export``)
- :mod:`.synth`     — synthetic logs with the real schema (tests, benchmark)
- :mod:`.progress`  — the terminal progress bar
- :mod:`.cli`       — ``register(subparsers)`` for the five commands

See docs/analysis.md.
"""
