"""Falsification searches over the unit cube: Bayesian optimisation, random, Hypothesis.

Importing this package is cheap; the searches live in its modules.
"""

#: Names accepted by ``--safety-search``; the default comes first.
SEARCH_NAMES = ("bo", "random", "hypothesis")
#: Points BO proposes at a time (``--safety-batch``): 1 usually spends fewer rollouts to the first
#: failure (docs/scaling.md), a batch lets worker processes run its rollouts side by side and
#: fits the GPs once per batch.
DEFAULT_BATCH = 4
#: The largest batch: the candidates BO scores per batch (``bo.CANDIDATES``), of which it picks.
MAX_BATCH = 1024
