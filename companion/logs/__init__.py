"""Run folders and telemetry logs, read back: ``tlog`` reads, ``summary`` sums up (``companion inspect``),
``plots`` draws, ``replay`` re-runs the pipeline on a recorded run (``companion replay``)."""
