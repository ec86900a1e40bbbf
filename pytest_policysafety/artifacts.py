"""What a reviewer opens for a failing spec (``--safety-artifacts DIR``).

For each failing spec, a folder ``DIR/<nodeid, made safe>/`` holds the shrunk counterexample as
``shrunk.*`` and, in ``counterexamples/``, the most severe one (``most_severe.*``) and the
representative of each failure mode (``distinct_1.*`` ..., largest mode first). Per counterexample:

* ``.npz``: ``observations`` (T + 1, *obs_shape), ``actions`` (T, *action_shape), ``rewards``
  (T,), ``robustness`` (T + 1, P) with the predicate names in ``predicates`` (P,), each
  recorded extra as ``extra_<name>`` (T + 1,) and each disturbance as ``disturbance_<label>``
  (T,);
* ``.csv``: one row per step ``t = 0 .. T``: the observation at ``t`` (named by the adapter),
  the action taken in it, each disturbance applied before that step (``push``,
  ``action_offset[0]``; :mod:`.disturbances`) and its reward (empty on the last row), extras
  and derived signals,
  and per predicate ``robustness_<predicate>`` (``robustness`` for a spec returning one float):
  the spec's robustness of the episode's first ``t`` steps (``trajectory.prefix(t)``; empty
  where the spec cannot score so short a prefix). The last row is the reported robustness; the
  first row with a negative one is the saddle step;
* ``.json``: params, robustness, saddle step, reset seed, steps, terminated, truncated, and
  ``disturbances``: label -> the T values applied, step by step.

``shrunk.png`` plots the shrunk counterexample's robustness and signals over time (needs the
``plots`` extra); with ``--safety-render``, ``shrunk.gif`` animates its episode (:mod:`.gif`). ``spec.json``
lists the folder's files; the next run of the spec removes exactly those before writing anew.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .policies import Policy
from .result import Counterexample, SpecResult
from .spec import SafetySpec
from .trajectory import Trajectory

PLOTS_HINT = "pip install 'pytest-policysafety[plots]'"
_INDEX = "spec.json"


class ArtifactWarning(UserWarning):
    """An artifact could not be written (a missing extra, an environment that does not render)."""


@dataclass
class SpecArtifacts:
    """The files written for one spec; ``problems``: what could not be written, and why."""

    folder: Path
    files: list[Path] = field(default_factory=list)
    plot: Path | None = None
    problems: list[str] = field(default_factory=list)

    def note(self) -> str:
        """The exception note pointing a reader at the files."""
        names = ", ".join(p.name for p in self.files if p.parent == self.folder)
        if any(p.parent != self.folder for p in self.files):
            names += ", counterexamples/ (the most severe and each failure mode's representative)"
        lines = [f"Artifacts in {self.folder}: {names}"]
        lines += [f"    {problem}" for problem in self.problems]
        return "\n".join(lines)


def spec_folder(root: Path, nodeid: str) -> Path:
    """``root / name``: ``name`` keeps the nodeid's letters, digits, ``.``, ``-`` and ``_``,
    turns ``::`` into ``__`` and every other run of characters into ``_``, and is at most 120
    characters (longer ones end in a hash of the nodeid)."""
    name = re.sub(r"[^A-Za-z0-9._-]+", "_", nodeid.replace("::", "__")).lstrip("._") or "spec"
    if len(name) > 120:
        name = name[:111] + "-" + hashlib.sha1(nodeid.encode()).hexdigest()[:8]
    return Path(root) / name


def clear_folder(folder: Path) -> None:
    """Remove the files an earlier run listed in ``folder/spec.json`` (nothing else)."""
    index = folder / _INDEX
    if not index.is_file():
        return
    try:
        listed = json.loads(index.read_text()).get("files", [])
    except (ValueError, AttributeError):
        listed = []
    for name in [*listed, _INDEX]:
        path = folder / name
        inside = not Path(name).is_absolute() and ".." not in Path(name).parts
        if inside and path.is_file():  # never a file outside the folder
            path.unlink()
    for sub in (folder / "counterexamples", folder):
        if sub.is_dir() and not any(sub.iterdir()):
            sub.rmdir()


def robustness_column(predicate: str) -> str:
    """The CSV column of ``predicate``: ``robustness`` for a spec returning one float."""
    return "robustness" if predicate == "robustness" else f"robustness_{predicate}"


def _observation_columns(trajectory: Trajectory) -> list[tuple[str, np.ndarray]]:
    observations = trajectory.observations
    if observations.ndim != 2:  # images and other structured observations: npz only
        return []
    by_index = {}
    for name, source in trajectory.channels.items():
        if isinstance(source, int) and not isinstance(source, bool):
            by_index.setdefault(source, name)
    return [(by_index.get(i, f"obs_{i}"), observations[:, i]) for i in range(observations.shape[1])]


def _cell(value: Any) -> str:
    value = float(value)
    return "" if math.isnan(value) else repr(value)  # repr round-trips the float exactly


def write_csv(path: Path, trajectory: Trajectory, series: Mapping[str, np.ndarray]) -> Path:
    """One row per step ``t = 0 .. T``; see the module docstring for the columns."""
    steps = len(trajectory)
    columns: list[tuple[str, np.ndarray]] = _observation_columns(trajectory)
    taken = {name for name, _ in columns}
    derived = {k: v for k, v in trajectory.named_signals().items() if k not in taken}
    actions = np.asarray(trajectory.actions, dtype=float).reshape(steps, -1)
    pad = np.full((1, actions.shape[1]), np.nan)
    actions = np.concatenate([actions, pad])
    if actions.shape[1] == 1:
        columns.append(("action", actions[:, 0]))
    else:
        columns += [(f"action_{i}", actions[:, i]) for i in range(actions.shape[1])]
    columns += [(label, np.append(values, np.nan)) for label, values in trajectory.disturbances.items()]
    columns.append(("reward", np.append(np.asarray(trajectory.rewards, dtype=float), np.nan)))
    columns += list(derived.items())
    columns += [(robustness_column(name), values) for name, values in series.items()]
    with path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["step", *(name for name, _ in columns)])
        for t in range(steps + 1):
            writer.writerow([t, *(_cell(values[t]) for _, values in columns)])
    return path


def write_npz(path: Path, trajectory: Trajectory, series: Mapping[str, np.ndarray]) -> Path:
    """Arrays as named in the module docstring; loads with ``np.load`` (no pickle)."""
    steps = len(trajectory)
    names = list(series)
    np.savez_compressed(
        path,
        observations=trajectory.observations,
        actions=np.asarray(trajectory.actions),
        rewards=np.asarray(trajectory.rewards, dtype=float),
        robustness=np.stack([series[n] for n in names], axis=1) if names else np.empty((steps + 1, 0)),
        predicates=np.array(names, dtype=str),
        **{f"extra_{k}": np.asarray(v) for k, v in trajectory.extras.items()},
        **{f"disturbance_{k}": np.asarray(v) for k, v in trajectory.disturbances.items()},
    )
    return path


def write_json(path: Path, nodeid: str, counterexample: Counterexample) -> Path:
    """Params (by bounds name), robustness, saddle step, seed and how the episode ended."""
    trajectory = counterexample.trajectory
    record = {
        "nodeid": nodeid,
        **counterexample.to_json(),
        "terminated": trajectory.terminated,
        "truncated": trajectory.truncated,
        "total_reward": trajectory.total_reward,
        "disturbances": {k: [float(v) for v in values] for k, values in trajectory.disturbances.items()},
    }
    path.write_text(json.dumps(record, indent=1) + "\n")
    return path


def _counterexamples(result: SpecResult) -> list[tuple[str, Counterexample]]:
    named = []
    if result.shrunk is not None:
        named.append(("shrunk", result.shrunk))
    if result.most_severe is not None:
        named.append(("most_severe", result.most_severe))
    named += [(f"distinct_{i}", c) for i, c in enumerate(result.counterexamples, start=1)]
    return named


def write_spec_artifacts(
    root: Path | str,
    nodeid: str,
    spec: SafetySpec,
    policy: Policy,
    result: SpecResult,
    fixtures: Mapping[str, Any] | None = None,
    *,
    render: bool = False,
) -> SpecArtifacts:
    """Write ``root/<nodeid>/`` for one spec and return what was written.

    Earlier files of this spec are removed first, so the folder always describes this run. Every
    spec with rollouts gets its failure map (``failure-map.png``). A failing spec gets every
    counterexample's ``.npz``, ``.csv`` and ``.json``, the shrunk one's plot (PNG) and, with
    ``render``, its GIF. Without the
    ``plots`` extra the data files are still written and ``problems`` says what to install.
    """
    folder = spec_folder(Path(root), nodeid)
    clear_folder(folder)
    artifacts = SpecArtifacts(folder)
    if not result.passed:
        folder.mkdir(parents=True, exist_ok=True)
        shrunk_series: dict[str, np.ndarray] = {}
        for name, counterexample in _counterexamples(result):
            series = spec.robustness_over_time(counterexample.trajectory, fixtures)
            if name == "shrunk":
                shrunk_series = series
                stem = folder / name
            else:
                (folder / "counterexamples").mkdir(exist_ok=True)
                stem = folder / "counterexamples" / name
            artifacts.files += [
                write_npz(stem.with_suffix(".npz"), counterexample.trajectory, series),
                write_csv(stem.with_suffix(".csv"), counterexample.trajectory, series),
                write_json(stem.with_suffix(".json"), nodeid, counterexample),
            ]
        if result.shrunk is not None:
            _write_pictures(artifacts, nodeid, spec, policy, result.shrunk, shrunk_series, fixtures, render)
    if result.evaluations:  # every spec, passing or failing, gets its failure map
        _write_failure_map(artifacts, nodeid, spec, result)
    if artifacts.files:
        _write_index(artifacts, nodeid, result)
    return artifacts


def _write_failure_map(artifacts: SpecArtifacts, nodeid: str, spec: SafetySpec, result: SpecResult) -> None:
    from .failure_map import write_failure_map

    artifacts.folder.mkdir(parents=True, exist_ok=True)
    try:
        path = artifacts.folder / "failure-map.png"
        artifacts.files.append(write_failure_map(spec, result, path, title=nodeid))
    except ImportError as exc:
        if not any(PLOTS_HINT in problem for problem in artifacts.problems):
            artifacts.problems.append(f"no failure map: {exc}")
    except ValueError as exc:  # nothing to map (a pair the spec cannot have, say)
        artifacts.problems.append(f"no failure map: {exc}")


def _write_pictures(
    artifacts: SpecArtifacts,
    nodeid: str,
    spec: SafetySpec,
    policy: Policy,
    shrunk: Counterexample,
    series: dict[str, np.ndarray],
    fixtures: Mapping[str, Any] | None,
    render: bool,
) -> None:
    try:
        from .plots import plot_counterexample
    except ImportError as exc:
        artifacts.problems.append(
            f"no plot: {(exc.name or 'matplotlib').split('.')[0]} is not installed; {PLOTS_HINT} "
            "(the trajectory data files are written)"
        )
        return
    nominal = spec.space.to_params(spec.nominal)
    used = spec.signals(shrunk.trajectory, fixtures)
    artifacts.plot = plot_counterexample(
        artifacts.folder / "shrunk.png", nodeid, shrunk, series, nominal, used
    )
    artifacts.files.append(artifacts.plot)
    if render:
        from .gif import render_counterexample

        gif, problem = render_counterexample(artifacts.folder / "shrunk.gif", spec, policy, shrunk, series)
        if gif is not None:
            artifacts.files.append(gif)
        else:
            artifacts.problems.append(f"no GIF: {problem}")


def _write_index(artifacts: SpecArtifacts, nodeid: str, result: SpecResult) -> None:
    index = {
        "nodeid": nodeid,
        "spec": result.spec,
        "outcome": "passed" if result.passed else "failed",
        "seed": result.seed,
        "episode_seed": result.episode_seed,
        "files": [p.relative_to(artifacts.folder).as_posix() for p in artifacts.files],
        "problems": artifacts.problems,
    }
    (artifacts.folder / _INDEX).write_text(json.dumps(index, indent=1) + "\n")


def html_extra(plot: Path) -> dict[str, Any]:
    """A pytest-html extra showing the PNG ``plot`` (embedded as base64)."""
    import base64

    from pytest_html import extras

    return extras.png(base64.b64encode(plot.read_bytes()).decode("ascii"), name="robustness over time")
