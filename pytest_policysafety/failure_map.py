"""A picture of where a spec fails: the GP's robustness surface over the two parameters that matter.

For each predicate, one :class:`~.search.gp.PredicateGP` is fitted to every rollout of the result
(the search's, and failing certification rollouts) in the unit cube. The plane is spanned by the
pair the caller or the spec names (``failure_map=("a", "b")``), else by the two dimensions with
the shortest ARD length scales of the lowest predicate's GP (the predicate with the lowest
robustness seen): the directions in which it changes fastest. Every other dimension is held at
the spec's nominal value. Each panel shows one predicate's posterior mean over the plane, its zero
contour (the predicted failure boundary), every rollout projected onto the plane and marked by
whether it violated that predicate, and the shrunk counterexample. A spec with one parameter gets
the posterior mean with a two-standard-deviation band along it instead.

Needs matplotlib (``pip install 'pytest-policysafety[plots]'``), imported when a map is drawn.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from .result import SpecResult
from .search.gp import PredicateGP
from .spec import SafetySpec

#: Grid points per axis of the plane.
RESOLUTION = 80
#: Hyperparameter refits (each at most ``REFIT_ITERATIONS`` L-BFGS steps) until the length scales
#: settle; the search stops early, a map is drawn once.
FIT_ROUNDS = 8


def _matplotlib() -> tuple[Any, Any, Any]:
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.colors import Normalize, TwoSlopeNorm
        from matplotlib.figure import Figure
    except ImportError:
        raise ImportError(
            "the failure map needs matplotlib: pip install 'pytest-policysafety[plots]'"
        ) from None
    return Figure, FigureCanvasAgg, (Normalize, TwoSlopeNorm)


def _points(spec: SafetySpec, result: SpecResult) -> tuple[np.ndarray, list[dict[str, float]]]:
    """Every distinct rollout of ``result``: unit-cube points (n, dim) and their robustness."""
    seen: dict[bytes, dict[str, float]] = {}
    rows = [(e.params, e.robustness) for e in result.evaluations]
    rows += [(c.params, c.robustness) for c in result.failures if c.evaluation is None]
    if result.shrunk is not None:
        rows.append((result.shrunk.params, result.shrunk.robustness))
    points = []
    for params, robustness in rows:
        u = spec.space.to_unit(spec.space.to_vector(params))
        if u.tobytes() not in seen:
            seen[u.tobytes()] = robustness
            points.append(u)
    if not points:
        raise ValueError(f"spec {spec.name!r}: the result has no rollouts to map")
    return np.array(points), list(seen.values())


def _fit(x: np.ndarray, y: np.ndarray, seed: int) -> PredicateGP:
    gp = PredicateGP(x.shape[1], seed)
    previous = gp.length_scales
    for _ in range(FIT_ROUNDS):
        gp.fit(x, y, optimise=True)
        if np.max(np.abs(np.log(gp.length_scales / previous))) < 1e-3:
            break
        previous = gp.length_scales
    return gp


def fit_predicates(
    spec: SafetySpec, result: SpecResult
) -> tuple[np.ndarray, list[dict[str, float]], dict[str, PredicateGP], list[str]]:
    """Every rollout's unit-cube point (n, dim) and robustness, one fitted GP per predicate, and
    the predicates ordered by the lowest robustness seen, lowest first."""
    x, scores = _points(spec, result)
    predicates = sorted(scores[0], key=lambda k: min(s[k] for s in scores))
    gps = {k: _fit(x, np.array([s[k] for s in scores]), result.seed) for k in predicates}
    return x, scores, gps, predicates


def sensitive_pair(gp: PredicateGP) -> tuple[int, int]:
    """Indices of the two dimensions with the shortest length scales, shortest first."""
    order = np.argsort(gp.length_scales, kind="stable")
    return int(order[0]), int(order[1])


def plane(
    spec: SafetySpec, gps: dict[str, PredicateGP], lowest: str, pair: tuple[str, str] | None
) -> tuple[tuple[int, ...], str]:
    """The dimensions to plot (two, or the only one) and why they were chosen.

    ``pair`` (labels), else the spec's ``failure_map``, else the two shortest length scales of
    the ``lowest`` predicate's GP.
    """
    labels = spec.space.labels()
    chosen = pair if pair is not None else spec.failure_map
    if chosen is not None:
        if len(chosen) != 2 or chosen[0] == chosen[1] or any(c not in labels for c in chosen):
            raise ValueError(f"spec {spec.name!r}: pair must be two different parameters of {labels}")
        return (labels.index(chosen[0]), labels.index(chosen[1])), "chosen"
    if spec.space.dim == 1:
        return (0,), "the only parameter"
    dims = sensitive_pair(gps[lowest])
    scales = gps[lowest].length_scales[list(dims)]
    return dims, f"most sensitive for {lowest!r} (length scales {scales[0]:.2g}, {scales[1]:.2g})"


def write_failure_map(
    spec: SafetySpec, result: SpecResult, path: Path, pair: tuple[str, str] | None = None
) -> Path:
    """Draw ``spec``'s failure map from ``result`` as a PNG at ``path``; returns ``path``.

    ``pair``: two dimension labels (``"name"`` or ``"name[i]"``) for the plane; default the
    spec's ``failure_map``, else the lowest predicate's two most sensitive dimensions.
    One panel per predicate, the lowest first.
    """
    Figure, FigureCanvasAgg, (Normalize, TwoSlopeNorm) = _matplotlib()
    labels = spec.space.labels()
    x, scores, gps, predicates = fit_predicates(spec, result)
    dims, why = plane(spec, gps, predicates[0], pair)
    nominal = spec.space.to_unit(spec.nominal)
    shrunk = result.shrunk
    shrunk_u = spec.space.to_unit(spec.space.to_vector(shrunk.params)) if shrunk is not None else None
    low, high = spec.space.low, spec.space.high

    def box(j: int, u: np.ndarray) -> np.ndarray:
        return low[j] + u * (high[j] - low[j])

    figure = Figure(figsize=(max(6.4, 5.4 * len(predicates)), 5.0), layout="constrained")
    FigureCanvasAgg(figure)
    axes = figure.subplots(1, len(predicates), squeeze=False)[0]
    a = dims[0]
    for ax, k in zip(axes, predicates, strict=True):
        y = np.array([s[k] for s in scores])
        if len(dims) == 2:
            b = dims[1]
            grid = np.linspace(0.0, 1.0, RESOLUTION)
            ga, gb = np.meshgrid(grid, grid)
            query = np.tile(nominal, (ga.size, 1))
            query[:, a], query[:, b] = ga.ravel(), gb.ravel()
            mean = gps[k].predict(query)[0].reshape(ga.shape)
            lo, hi = float(mean.min()), float(mean.max())
            # white at 0; where both signs occur each gets its full half of the colour map
            if lo < 0 < hi:
                norm, ticks = TwoSlopeNorm(0.0, lo, hi), [lo, lo / 2, 0.0, hi / 2, hi]
            else:
                reach = max(abs(lo), abs(hi), 1e-12)
                norm, ticks = Normalize(-reach, reach), None
            image = ax.imshow(
                mean,
                origin="lower",
                extent=(low[a], high[a], low[b], high[b]),
                aspect="auto",
                cmap="RdBu",
                norm=norm,
                interpolation="bilinear",
            )
            figure.colorbar(
                image, ax=ax, ticks=ticks, format="%.3g", label=f"{k}: GP posterior mean (red: violated)"
            )
            if lo < 0 < hi:
                ax.contour(box(a, ga), box(b, gb), mean, levels=[0.0], colors="black", linewidths=1.6)
            px, py = box(a, x[:, a]), box(b, x[:, b])
            star = box(b, shrunk_u[b]) if shrunk_u is not None else None
            ax.set_ylabel(labels[b])
        else:
            grid = np.linspace(0.0, 1.0, RESOLUTION * 4)
            mean, sd = gps[k].predict(grid[:, None])
            ax.fill_between(box(a, grid), mean - 2 * sd, mean + 2 * sd, color="tab:blue", alpha=0.2)
            ax.plot(box(a, grid), mean, color="tab:blue", label="GP posterior mean, 2 sd band")
            ax.axhline(0.0, color="black", linewidth=1.2)
            px, py = box(a, x[:, a]), y
            star = shrunk.robustness[k] if shrunk is not None else None
            ax.set_ylabel(k)
        _outcomes(ax, px, py, y < 0, k)
        if shrunk_u is not None:
            ax.scatter(
                [box(a, shrunk_u[a])],
                [star],
                s=260,
                marker="*",
                c="gold",
                zorder=5,
                edgecolors="black",
                linewidths=1.0,
                label="shrunk counterexample",
            )
        ax.set_xlabel(labels[a])
        ax.set_title(f"predicate {k!r}")
        ax.legend(loc="best", fontsize=7, framealpha=0.8)
    others = "others at nominal; " if spec.space.dim > len(dims) else ""
    line = "black line: predicted failure boundary (mean 0)" if len(dims) == 2 else "black line: robustness 0"
    figure.suptitle(
        f"{spec.name}: {'passed' if result.passed else 'failed'}; {len(x)} rollouts, projected\n"
        f"plane: {why}\n{others}{line}",
        fontsize=9,
    )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, format="png", dpi=110)
    return path


def _outcomes(ax: Any, px: np.ndarray, py: np.ndarray, violated: np.ndarray, predicate: str) -> None:
    """Rollouts at (px, py) (n,), as open dots where ``predicate`` held and red crosses where not."""
    held, failed = (f"satisfies {predicate}", f"violates {predicate}")
    if predicate == "robustness":  # a single-predicate spec: the predicate is the spec
        held, failed = "passes", "fails"
    edges = {"edgecolors": "black", "linewidths": 0.6}
    ax.scatter(
        px[~violated],
        py[~violated],
        s=14,
        c="white",
        zorder=3,
        **edges,
        label=f"{held} ({(~violated).sum()})",
    )
    ax.scatter(
        px[violated],
        py[violated],
        s=34,
        c="red",
        marker="X",
        zorder=4,
        **edges,
        label=f"{failed} ({violated.sum()})",
    )
