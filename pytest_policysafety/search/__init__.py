"""Falsification searches over the unit cube: Bayesian optimisation, random, Hypothesis.

Importing this package is cheap; the searches live in its modules.
"""

#: Names accepted by ``--safety-search``; the default comes first.
SEARCH_NAMES = ("bo", "random", "hypothesis")
