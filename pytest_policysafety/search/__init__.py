"""Falsification searches over the unit cube: Bayesian optimisation, random, Hypothesis.

Importing this package is cheap; the searches live in its modules.
"""

#: Names accepted by ``--safety-search``; the default comes first.
SEARCH_NAMES = ("bo", "random", "hypothesis")
#: Points BO proposes at a time (``--safety-batch``): 1 spends the fewest rollouts, a batch lets
#: worker processes run its rollouts side by side and costs the GP a quarter of the fits.
DEFAULT_BATCH = 4
