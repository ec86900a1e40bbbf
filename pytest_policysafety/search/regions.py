"""Failure regions: which failures are one failure mode, and what the search skips.

Everything here works in the unit cube ``[0, 1]^d``, on the posterior means ``mu_k`` of the
predicates' GPs (:class:`.gp.PredicateGP`, ARD Matern-5/2).

**Connected.** Two points ``a`` and ``b`` are connected below a level ``c`` by a mean ``mu``
when ``mu(a + t (b - a)) < c`` at each of the :data:`SEGMENT_POINTS` evenly spaced interior
points ``t = 1 / (S + 1), ..., S / (S + 1)`` of the segment between them.

**Failure modes** (:func:`group_failures`). With one GP per predicate that some failure violates
(fitted, hyperparameters optimised, on every evaluation), two failures are one mode when at each
of the segment's interior points some predicate has ``mu_k < sigma_k`` (its posterior mean below
one posterior standard deviation: the GP does not rule out a failure there); modes are the
connected components (single linkage, by union-find) of that relation. Only each failure's
:data:`NEIGHBOURS` nearest failures are tested, in the metric ``||(a - b) / l||`` with ``l`` the
smallest length scale per dimension over those GPs, so that a parameter the predicates ignore
(a long length scale) does not keep two failures of one mode apart. When a GP's fitted noise
sits at its upper bound (it explains part of the data as noise), a failure left alone in a mode
that no GP reproduces (every posterior mean at it is >= 0) joins the mode of its nearest failure
that some GP does reproduce: the fit gives no evidence of a region of its own.

**Removal** (:class:`FoundModes`, the search's Algorithm 1 step "remove the failure region"):
a point ``u`` is removed when it lies within ``r = distinct_radius * sqrt(d)`` of a failing
point (:class:`FailureRegions`), or, for some predicate ``k`` with failures, the GP's own
estimate of a found mode holds it: ``mu_k(u) < m_k`` and ``u`` is connected below ``m_k`` to its
nearest failure of ``k`` (same metric, ``k``'s length scales), with the margin
``m_k = REMOVAL_MARGIN * s_k`` (``s_k``: the standard deviation of ``k``'s observations). The
margin removes the found valley's rim as well as its floor, so the search's next points go to
other valleys, not to the shell just outside the failures already found.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
from scipy.spatial import cKDTree

from .gp import BOUNDS, PredicateGP

#: Interior points of a segment at which a connection is tested.
SEGMENT_POINTS = 8
#: Nearest failures each failure is tested against when grouping failures into modes.
NEIGHBOURS = 8
#: Removal margin, in standard deviations of the predicate's observations. Chosen on tuning seeds
#: 100-105 of ``benchmarks/failure_modes.py`` (0.25: 39% of the later rollouts in the found
#: ball's shell; 0.4: one seed of six missed a ball; 0.5: 1% in the shell, every ball found).
REMOVAL_MARGIN = 0.5
#: A fitted noise variance at (within 1% of) its upper bound: the fit reads the scatter as noise.
NOISE_CEILING = 0.99 * BOUNDS[2][1]
#: Points predicted at once (bounds the kernel matrix: CHUNK x n).
_CHUNK = 4096

Mean = Callable[[np.ndarray], np.ndarray]
"""A posterior mean: points (m, dim) -> (m,)."""


def connected_below(mean: Mean, a: np.ndarray, b: np.ndarray, level: float | np.ndarray) -> np.ndarray:
    """For segments from ``a`` (p, dim) to ``b`` (p, dim): True (p,) where ``mean`` is below
    ``level`` at all :data:`SEGMENT_POINTS` interior points of the segment."""
    p, dim = a.shape
    if not p:
        return np.zeros(0, dtype=bool)
    t = np.arange(1, SEGMENT_POINTS + 1) / (SEGMENT_POINTS + 1)
    samples = (a[:, None, :] + t[None, :, None] * (b - a)[:, None, :]).reshape(-1, dim)
    values = np.concatenate([mean(samples[i : i + _CHUNK]) for i in range(0, len(samples), _CHUNK)])
    return (values.reshape(p, SEGMENT_POINTS) < level).all(1)


def connected_failing(gps: Sequence[PredicateGP], a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """For segments from ``a`` (p, dim) to ``b`` (p, dim): True (p,) where, at every one of the
    :data:`SEGMENT_POINTS` interior points, some GP's posterior mean is below one posterior
    standard deviation (``mu_k < sigma_k``): no predicate's GP rules out, at one standard
    deviation, that the segment stays in the failure region."""
    p, dim = a.shape
    if not p:
        return np.zeros(0, dtype=bool)
    t = np.arange(1, SEGMENT_POINTS + 1) / (SEGMENT_POINTS + 1)
    samples = (a[:, None, :] + t[None, :, None] * (b - a)[:, None, :]).reshape(-1, dim)
    inside = np.zeros(len(samples), dtype=bool)
    for gp in gps:
        for i in range(0, len(samples), _CHUNK):
            mean, std = gp.predict(samples[i : i + _CHUNK])
            inside[i : i + _CHUNK] |= mean < std
    return inside.reshape(p, SEGMENT_POINTS).all(1)


def group_failures(points: np.ndarray, robustness: Sequence[dict[str, float]], seed: int) -> list[np.ndarray]:
    """The failure modes among evaluated ``points`` (n, dim) of the unit cube.

    ``robustness[i]`` is point ``i``'s robustness per predicate; a point fails when one is
    negative. Returns one array of row indices of ``points`` per mode (every failing row in
    exactly one), largest mode first, ties by the first row; [] when nothing fails.
    Deterministic in (points, robustness, seed): ``seed`` seeds the GPs' hyperparameter subset.
    """
    x = np.asarray(points, dtype=float)
    names = list(robustness[0]) if len(robustness) else []
    y = np.array([[r[k] for k in names] for r in robustness], dtype=float).reshape(len(x), len(names))
    failing = np.flatnonzero((y < 0).any(1))
    if failing.size <= 1:
        return [failing] if failing.size else []
    unique, first = np.unique(x, axis=0, return_index=True)  # a repeated point would make K singular
    gps = []
    for k in np.flatnonzero((y[failing] < 0).any(0)):
        gp = PredicateGP(x.shape[1], seed)
        gp.fit(unique, y[first, k], optimise=True)
        gps.append(gp)

    f = x[failing]
    scaled = f / np.min([gp.length_scales for gp in gps], axis=0)
    _, neighbours = cKDTree(scaled).query(scaled, k=min(NEIGHBOURS + 1, len(f)))
    pairs = np.unique(
        np.sort(np.column_stack([np.repeat(np.arange(len(f)), neighbours.shape[1]), neighbours.ravel()]), 1),
        axis=0,
    )
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]
    joined = pairs[connected_failing(gps, f[pairs[:, 0]], f[pairs[:, 1]])]
    parent = np.arange(len(f))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    def union(i: int, j: int) -> None:
        ri, rj = root(i), root(j)
        if ri != rj:
            parent[max(ri, rj)] = min(ri, rj)

    for i, j in joined:
        union(i, j)
    # A GP whose noise sits at its upper bound explains part of the data as noise. A failure
    # it leaves alone in a mode and that no GP reproduces (every mean at it is >= 0) is then no
    # evidence of a region of its own: it joins the mode of its nearest reproduced failure.
    roots = np.array([root(i) for i in range(len(f))])
    if any(gp.noise >= NOISE_CEILING for gp in gps):
        seen = (np.array([gp.predict_mean(f) for gp in gps]) < 0).any(0)
        unseen = np.flatnonzero(~seen & (np.bincount(roots, minlength=len(f))[roots] == 1))
        if unseen.size and seen.any():
            anchors = np.flatnonzero(seen)
            _, nearest = cKDTree(scaled[anchors]).query(scaled[unseen], k=1)
            for i, j in zip(unseen, anchors[np.atleast_1d(nearest)], strict=True):
                union(int(i), int(j))
            roots = np.array([root(i) for i in range(len(f))])
    modes = [failing[roots == r] for r in np.unique(roots)]
    return sorted(modes, key=lambda m: (-len(m), m[0]))


class FailureRegions:
    """The failing points found so far, and the balls around them that the search skips."""

    def __init__(self, dim: int, distinct_radius: float) -> None:
        self.dim = dim
        self.radius = float(distinct_radius) * float(np.sqrt(dim))
        self.points = np.empty((0, dim))
        self._tree: cKDTree | None = None  # of ``points``, built when first needed after an add

    def add(self, u: np.ndarray) -> None:
        """Record a failing point ``u`` (dim,)."""
        self.points = np.vstack([self.points, np.asarray(u, dtype=float).reshape(1, self.dim)])
        self._tree = None

    def allowed(self, u: np.ndarray) -> np.ndarray:
        """For points ``u`` (m, dim): True (m,) where no failing point's ball contains them.

        Exact Euclidean distances to the nearest failing point, from a k-d tree: 0.5 ms for 1024
        points against 175 failures in 7-D, where the pairwise distance array took 6 ms.
        """
        u = np.atleast_2d(u)
        if not self.points.shape[0]:
            return np.ones(u.shape[0], dtype=bool)
        if self._tree is None:
            self._tree = cKDTree(self.points)
        nearest, _ = self._tree.query(u, k=1, distance_upper_bound=self.radius)
        return nearest >= self.radius


class FoundModes:
    """The GPs' estimate of the failure modes found so far (the module docstring's removal rule).

    ``models``: per predicate with failures, its GP (as fitted on every evaluation so far) and its
    failing observed points (f, dim). ``margins``: ``m_k`` per model.
    """

    def __init__(self, models: Sequence[tuple[PredicateGP, np.ndarray]], margins: Sequence[float]) -> None:
        self.models = [
            (gp, failures, float(margin), cKDTree(failures / gp.length_scales))
            for (gp, failures), margin in zip(models, margins, strict=True)
            if len(failures)
        ]

    def contains(self, u: np.ndarray) -> np.ndarray:
        """True (m,) for the points ``u`` (m, dim) that lie in a found mode."""
        u = np.atleast_2d(u)
        inside = np.zeros(len(u), dtype=bool)
        for gp, failures, margin, tree in self.models:
            low = np.flatnonzero(~inside)
            low = low[gp.predict_mean(u[low]) < margin]
            if low.size:
                _, nearest = tree.query(u[low] / gp.length_scales, k=1)
                inside[low] = connected_below(gp.predict_mean, u[low], failures[nearest], margin)
        return inside
