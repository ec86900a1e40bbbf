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
#: Below this mean certainty (``1 - sd / prior sd``) over the plane, a panel says the GP is unsure.
UNSURE = 0.15
#: Hyperparameter refits (each at most ``REFIT_ITERATIONS`` L-BFGS steps) until the length scales
#: settle; the search stops early, a map is drawn once.
FIT_ROUNDS = 8


def _matplotlib() -> Any:
    """The matplotlib modules the map draws with, or an ImportError saying what to install."""
    try:
        import matplotlib
        import matplotlib.backends.backend_agg
        import matplotlib.cm
        import matplotlib.colors
        import matplotlib.figure
    except ImportError:
        raise ImportError(
            "the failure map needs matplotlib: pip install 'pytest-policysafety[plots]'"
        ) from None
    return matplotlib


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
    spec: SafetySpec,
    result: SpecResult,
    path: Path,
    pair: tuple[str, str] | None = None,
    *,
    title: str | None = None,
) -> Path:
    """Draw ``spec``'s failure map from ``result`` as a PNG at ``path``; returns ``path``.

    ``pair``: two dimension labels (``"name"`` or ``"name[i]"``) for the plane; default the
    spec's ``failure_map``, else the lowest predicate's two most sensitive dimensions.
    ``title``: what the map is titled by (the test's node id, with any parametrize id); default
    the spec's name. One panel per predicate, the lowest first.
    """
    mpl = _matplotlib()
    x, scores, gps, predicates = fit_predicates(spec, result)
    dims, why = plane(spec, gps, predicates[0], pair)
    figure = mpl.figure.Figure(figsize=(max(6.4, 5.4 * len(predicates)), 5.0), layout="constrained")
    mpl.backends.backend_agg.FigureCanvasAgg(figure)
    axes = figure.subplots(1, len(predicates), squeeze=False)[0]
    labels = spec.space.labels()
    view = _View(spec, dims)
    shrunk = result.shrunk
    for ax, k in zip(axes, predicates, strict=True):
        y = np.array([s[k] for s in scores])
        title = f"predicate {k!r}"
        if len(dims) == 2:
            if _surface(mpl, figure, ax, gps[k], view, k) < UNSURE:
                title += "\nthe GP is unsure over this plane: read the rollouts"
            px, py = view.box(0, x[:, dims[0]]), view.box(1, x[:, dims[1]])
            ax.set_ylabel(labels[dims[1]])
        else:
            _curve(ax, gps[k], view)
            px, py = view.box(0, x[:, dims[0]]), y
            ax.set_ylabel(k)
        _outcomes(ax, px, py, y < 0, k)
        if shrunk is not None:
            u = spec.space.to_unit(spec.space.to_vector(shrunk.params))
            sy = view.box(1, u[dims[1]]) if len(dims) == 2 else shrunk.robustness[k]
            ax.scatter(
                [view.box(0, u[dims[0]])],
                [sy],
                s=260,
                marker="*",
                c="gold",
                zorder=5,
                edgecolors="black",
                linewidths=1.0,
                label="shrunk counterexample",
            )
        ax.set_xlabel(labels[dims[0]])
        ax.set_title(title, fontsize=10)
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=3, fontsize=7, frameon=False)
    others = "; others at nominal" if spec.space.dim > len(dims) else ""
    outcome = "passed" if result.passed else "failed"
    key = (
        "black line: predicted failure boundary (mean 0); faded where the GP is unsure"
        if len(dims) == 2
        else "black line: robustness 0"
    )
    figure.suptitle(
        f"{title or spec.name}: {outcome}; {len(x)} rollouts, projected onto the plane\n"
        f"plane: {why}{others}\n{key}",
        fontsize=9,
    )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, format="png", dpi=110)
    return path


class _View:
    """The plotted dimensions ``dims`` of ``spec``, and the map from unit to box coordinates."""

    def __init__(self, spec: SafetySpec, dims: tuple[int, ...]) -> None:
        self.dims = dims
        self.nominal = spec.space.to_unit(spec.nominal)
        self.low = spec.space.low[list(dims)]
        self.high = spec.space.high[list(dims)]

    def box(self, axis: int, u: np.ndarray) -> np.ndarray:
        return self.low[axis] + u * (self.high[axis] - self.low[axis])


def _surface(mpl: Any, figure: Any, ax: Any, gp: PredicateGP, view: _View, predicate: str) -> float:
    """The posterior mean over the plane, faded to grey as the posterior sd nears the prior sd.

    Returns the mean over the plane of ``1 - sd / prior sd``: near 0 where the GP knows nothing
    of this plane (the rollouts lie far from it, or the robustness has no smooth structure).
    """
    a, b = view.dims
    grid = np.linspace(0.0, 1.0, RESOLUTION)
    ga, gb = np.meshgrid(grid, grid)
    query = np.tile(view.nominal, (ga.size, 1))
    query[:, a], query[:, b] = ga.ravel(), gb.ravel()
    mean, sd = (v.reshape(ga.shape) for v in gp.predict(query))
    lo, hi = float(mean.min()), float(mean.max())
    if lo < 0 < hi:  # white at 0, each sign with its full half of the colour map
        norm, ticks = mpl.colors.TwoSlopeNorm(0.0, lo, hi), [lo, lo / 2, 0.0, hi / 2, hi]
    else:
        reach = max(abs(lo), abs(hi), 1e-12)
        norm, ticks = mpl.colors.Normalize(-reach, reach), None
    cmap = mpl.colormaps["RdBu"]
    known = np.clip(1.0 - sd / (gp.y_scale * np.sqrt(gp.amplitude)), 0.0, 1.0)[..., None]
    rgb = known * cmap(norm(mean))[..., :3] + (1.0 - known) * 0.82
    extent = (view.low[0], view.high[0], view.low[1], view.high[1])
    ax.imshow(rgb, origin="lower", extent=extent, aspect="auto", interpolation="bilinear")
    mappable = mpl.cm.ScalarMappable(norm=norm, cmap=cmap)
    label = f"{predicate}: GP posterior mean (red: violated)"
    figure.colorbar(mappable, ax=ax, ticks=ticks, format="%.3g", label=label)
    if lo < 0 < hi:
        ax.contour(view.box(0, ga), view.box(1, gb), mean, levels=[0.0], colors="black", linewidths=1.6)
    return float(known.mean())


def _curve(ax: Any, gp: PredicateGP, view: _View) -> None:
    """The posterior mean with a two-standard-deviation band along the only dimension."""
    grid = np.linspace(0.0, 1.0, RESOLUTION * 4)
    mean, sd = gp.predict(grid[:, None])
    ax.fill_between(view.box(0, grid), mean - 2 * sd, mean + 2 * sd, color="tab:blue", alpha=0.2)
    ax.plot(view.box(0, grid), mean, color="tab:blue", label="GP posterior mean, 2 sd band")
    ax.axhline(0.0, color="black", linewidth=1.2)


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
