"""Failure modes: failures that one failure region connects are one mode (real GP fits)."""

import numpy as np

from pytest_policysafety.search import regions
from pytest_policysafety.search.gp import PredicateGP
from pytest_policysafety.search.regions import FoundModes, connected_below, group_failures


def test_a_parameter_that_does_not_matter_does_not_split_a_mode():
    u = np.random.default_rng(3).random((120, 3))
    y = np.abs(u[:, 0] - 0.5) - 0.15  # fails in the one slab |u0 - 0.5| < 0.15, spread over u1 and u2
    modes = group_failures(u, [{"f": v} for v in y], seed=0)
    failing = np.flatnonzero(y < 0)
    assert len(failing) > 20
    assert len(modes) == 1
    assert np.array_equal(np.sort(modes[0]), failing)
    # the failures span the whole box in the two parameters that do not matter
    assert np.ptp(u[failing, 1]) > 0.8 and np.ptp(u[failing, 2]) > 0.8


def test_a_failure_that_a_noise_bound_gp_does_not_reproduce_is_not_a_mode_of_its_own(monkeypatch):
    rng = np.random.default_rng(8)
    u = rng.random((150, 3))
    y = np.abs(u[:, 0] - 0.5) - 0.15 + rng.normal(0, 0.15, 150)  # one slab, noisy robustness
    gp = PredicateGP(3, 0)
    gp.fit(u, y, optimise=True)
    assert gp.noise >= regions.NOISE_CEILING  # the fit reads the scatter as noise
    scores = [{"f": v} for v in y]
    modes = group_failures(u, scores, seed=0)
    assert len(modes) == 1 and np.array_equal(np.sort(modes[0]), np.flatnonzero(y < 0))
    monkeypatch.setattr(regions, "NOISE_CEILING", np.inf)  # without the rule: a stray single "mode"
    alone = [m for m in group_failures(u, scores, seed=0) if len(m) == 1]
    assert len(alone) == 1 and gp.predict_mean(u[alone[0]])[0] >= 0


def test_two_separate_regions_are_two_modes_largest_first():
    u = np.random.default_rng(4).random((150, 3))
    y = np.minimum(np.abs(u[:, 0] - 0.12), np.abs(u[:, 0] - 0.9)) - 0.1  # slabs near 0.12 and 0.9
    modes = group_failures(u, [{"f": v} for v in y], seed=0)
    assert len(modes) == 2
    assert len(modes[0]) >= len(modes[1])
    sides = [set((u[m, 0] > 0.5).tolist()) for m in modes]
    assert sorted(map(sorted, sides)) == [[False], [True]]  # each mode on one side, nothing mixed


def test_grouping_is_deterministic_and_handles_one_or_no_failure():
    u = np.random.default_rng(5).random((60, 2))
    y = [{"a": float(np.linalg.norm(p - 0.3)) - 0.2, "b": 1.0} for p in u]
    first, again = group_failures(u, y, seed=1), group_failures(u, y, seed=1)
    assert [m.tolist() for m in first] == [m.tolist() for m in again]
    assert group_failures(u, [{"a": 1.0}] * 60, seed=0) == []
    one = [{"a": -1.0 if i == 7 else 1.0} for i in range(60)]
    assert [m.tolist() for m in group_failures(u, one, seed=0)] == [[7]]


def test_a_found_mode_removes_its_valley_but_not_a_separate_one():
    u = np.random.default_rng(6).random((80, 2))
    centres = np.array([[0.25, 0.25], [0.75, 0.75]])
    y = np.linalg.norm(u[:, None] - centres[None], axis=-1).min(1) - 0.1
    gp = PredicateGP(2, 0)
    gp.fit(u, y, optimise=True)
    first_ball = np.linalg.norm(u - centres[0], axis=1) < 0.1
    found = FoundModes([(gp, u[(y < 0) & first_ball])], [0.05])
    inside = found.contains(np.array([[0.25, 0.25], [0.3, 0.25], [0.75, 0.75], [0.5, 0.5]]))
    assert inside.tolist() == [True, True, False, False]
    # the segment test itself: below 0 inside one ball, not across the ridge between them
    a, b = np.array([[0.22, 0.25], [0.25, 0.25]]), np.array([[0.28, 0.25], [0.75, 0.75]])
    assert connected_below(gp.predict_mean, a, b, 0.0).tolist() == [True, False]
