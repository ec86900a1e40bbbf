"""The plot of a counterexample (the ``plots`` extra: matplotlib). Imported only to draw it."""

from __future__ import annotations

import textwrap
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure  # no pyplot: the user's backend and figures stay untouched

from .result import Counterexample

#: Signals drawn below the robustness panel, at most.
MAX_PLOTTED_SIGNALS = 6
#: Disturbances drawn between the robustness panel and the signals, at most.
MAX_PLOTTED_DISTURBANCES = 4

_VIOLATED = "#c62828"
_DISTURBANCE = "#1565c0"


def describe_params(params: Mapping[str, Any], nominal: Mapping[str, Any] | None = None) -> str:
    """``params`` as ``name=value`` with 4 significant digits; a value that differs from
    ``nominal`` (same shape as ``params``) is followed by the nominal one in brackets."""

    def short(value: Any, base: Any) -> str:
        if isinstance(value, list | tuple):
            bases = base if isinstance(base, list | tuple) else [None] * len(value)
            return "[" + ", ".join(short(v, b) for v, b in zip(value, bases, strict=True)) + "]"
        text = f"{value:.4g}" if isinstance(value, float) else str(value)
        if base is not None and not np.isclose(value, base, rtol=1e-6, atol=1e-9):
            text += f" (nominal {base:.4g})"
        return text

    nominal = nominal or {}
    return ", ".join(f"{name}={short(value, nominal.get(name))}" for name, value in params.items())


def _predicate_label(name: str) -> str:
    return "the spec's robustness" if name == "robustness" else f"predicate {name}"


def _signals(counterexample: Counterexample, used: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The signals drawn below the robustness: the ones the spec's formulas compare (``used``,
    label -> (T + 1,), derived ones included) first, then the adapter's named ones; the raw
    observation components only when neither names any. At most MAX_PLOTTED_SIGNALS."""
    steps = len(counterexample.trajectory) + 1
    signals = {k: v for k, v in used.items() if np.shape(v) == (steps,)}
    for name, values in counterexample.trajectory.named_signals().items():
        signals.setdefault(name, values)
    if not signals:
        observations = counterexample.trajectory.observations.reshape(steps, -1)
        signals = {f"obs[{i}]": observations[:, i] for i in range(observations.shape[1])}
    return dict(list(signals.items())[:MAX_PLOTTED_SIGNALS])


def scale_groups(series: Mapping[str, np.ndarray], ratio: float = 10.0) -> list[list[str]]:
    """Predicates grouped by the scale of their robustness (largest finite absolute value): a
    group's scales are within ``ratio`` of each other, so a return (scale 150) gets a panel of its
    own instead of flattening a speed (scale 3). Groups in order of scale, smallest first."""

    def scale(values: np.ndarray) -> float:
        finite = np.abs(values[np.isfinite(values)])
        return float(finite.max()) if finite.size else 0.0

    groups: list[list[str]] = []
    first = 0.0
    for name in sorted(series, key=lambda k: scale(series[k])):
        if groups and scale(series[name]) <= ratio * max(first, 1e-12):
            groups[-1].append(name)
        else:
            groups.append([name])
            first = scale(series[name])
    return groups


def plot_counterexample(
    path: Path,
    spec_name: str,
    counterexample: Counterexample,
    series: Mapping[str, np.ndarray],
    nominal: Mapping[str, Any] | None = None,
    used: Mapping[str, np.ndarray] | None = None,
) -> Path:
    """Write a PNG of ``counterexample``: the robustness of each predicate on the episode up to
    step t (``series``: predicate -> (T + 1,)) against the bound 0, with the violated side shaded
    and the saddle step marked (one panel per scale of robustness, :func:`scale_groups`), above
    the disturbances applied during the episode (if any), then the signals over the same steps:
    ``used`` (label -> (T + 1,), the signals the spec's formulas compare) first, then the
    environment's named ones. ``spec_name`` titles it (the node id).
    ``nominal`` (params shaped like the counterexample's) marks the values that differ from it."""
    trajectory = counterexample.trajectory
    steps = np.arange(len(trajectory) + 1)
    disturbances = dict(list(trajectory.disturbances.items())[:MAX_PLOTTED_DISTURBANCES])
    signals = _signals(counterexample, used or {})
    groups = scale_groups(series) or [[]]
    panels = len(disturbances) + len(signals)
    saddle = counterexample.saddle_step
    fig = Figure(figsize=(11, 1.6 + 3.0 * len(groups) + 1.2 * panels), layout="constrained", dpi=100)
    ratios = {"height_ratios": [3] * len(groups) + [1] * panels}
    axes = np.atleast_1d(fig.subplots(len(groups) + panels, 1, sharex=True, gridspec_kw=ratios))
    top = axes[0]

    violated = ", ".join(f"{k} = {v:.4g}" for k, v in counterexample.robustness.items() if v < 0)
    ended = "terminated" if trajectory.terminated else "truncated" if trajectory.truncated else "ended"
    when = (
        f"first violated at step {saddle} (the saddle step)"
        if saddle is not None
        else "violated only by the whole episode"
    )
    fig.suptitle(f"{spec_name}: violated, {violated}", fontsize=13, fontweight="bold")
    details = (
        f"Shrunk counterexample, reset seed {trajectory.seed}: "
        f"{describe_params(counterexample.params, nominal)}. "
        f"{when[0].upper()}{when[1:]}; episode {ended} after {len(trajectory)} steps."
    )
    top.set_title("\n".join(textwrap.wrap(details, 130)), fontsize=9.5, loc="left")

    colours = {name: f"C{i}" for i, name in enumerate(series)}
    for ax, group in zip(axes, groups, strict=False):
        _robustness_panel(ax, steps, {k: series[k] for k in group}, colours, saddle)
    if saddle is not None:
        for ax in axes:
            ax.axvline(saddle, color=_VIOLATED, linestyle="--", linewidth=1.4)
        late = saddle > 0.6 * len(trajectory)  # write the label on the roomier side of the line
        top.text(
            saddle,
            0.97,
            f"saddle step {saddle} " if late else f" saddle step {saddle}",
            transform=top.get_xaxis_transform(),
            ha="right" if late else "left",
            va="top",
            color=_VIOLATED,
            fontsize=9.5,
            fontweight="bold",
        )
    disturbance_axes = axes[len(groups) : len(groups) + len(disturbances)]
    if disturbances:
        disturbance_axes[0].set_title("disturbances, applied before each step", fontsize=9.5, loc="left")
    for ax, (name, values) in zip(disturbance_axes, disturbances.items(), strict=True):
        # the value before step t holds until step t + 1: a step drawn "post" over t = 0 .. T
        ax.step(steps, np.append(values, values[-1:]), where="post", linewidth=1.5, color=_DISTURBANCE)
        ax.set_ylabel(name, rotation=0, ha="right", va="center")
        ax.grid(alpha=0.3)
    signal_axes = axes[len(groups) + len(disturbances) :]
    if signals:
        signal_axes[0].set_title("the episode's signals", fontsize=9.5, loc="left")
    for ax, (name, values) in zip(signal_axes, signals.items(), strict=True):
        ax.plot(steps, values, linewidth=1.3, color="#37474f")
        ax.set_ylabel(name, rotation=0, ha="right", va="center")
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("step t")
    axes[-1].set_xlim(0, len(trajectory) * 1.02 + 1)  # room for a saddle step at the very end
    fig.savefig(path, format="png")
    return path


def _robustness_panel(
    ax: Any,
    steps: np.ndarray,
    series: Mapping[str, np.ndarray],
    colours: Mapping[str, str],
    saddle: int | None,
) -> None:
    """One panel of predicates of a similar scale: their robustness over the steps (T + 1,)
    against the bound 0, the violated side shaded, the saddle step's value marked."""
    finite = np.concatenate([v[np.isfinite(v)] for v in series.values()] + [np.zeros(1)])
    low, high = float(finite.min()), float(finite.max())
    pad = 0.1 * (high - low or 1.0)
    ax.set_ylim(low - pad, high + pad)
    ax.axhspan(low - pad, 0.0, color=_VIOLATED, alpha=0.1, label="violated: robustness < 0")
    ax.axhline(0.0, color="black", linewidth=1.2, label="bound: robustness 0")
    for name, values in series.items():
        shown = np.where(np.isfinite(values), values, np.nan)
        label = f"{_predicate_label(name)}: final {values[-1]:.4g}"
        ax.step(steps, shown, where="post", linewidth=2, label=label, color=colours[name])
        if saddle is not None and values[saddle] < 0:
            ax.plot([saddle], [shown[saddle]], "o", color=colours[name], markersize=7)
    ax.set_ylabel("robustness of the episode\nup to step t")
    ax.grid(alpha=0.3)
    handles, labels = ax.get_legend_handles_labels()
    order = [*range(2, len(handles)), 0, 1]  # the predicates first, then the bound and its side
    ax.legend(
        [handles[i] for i in order], [labels[i] for i in order], loc="best", fontsize=9.5, framealpha=0.9
    )
