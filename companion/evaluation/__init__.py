"""Depth enhancers scored against ground truth: ``metrics`` (the sums and rates), ``tables`` (text and
docs/results.md), ``figures`` (``--plots``). The run over the data is ``companion.commands.eval``."""
