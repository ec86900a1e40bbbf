"""``pytest --refine``: refine the failing policy after the specs ran, re-check, keep the best."""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from ..errors import SpecError
from ..falsify import SearchInterrupted
from ..known import misfit
from ..notes import counted
from ..options import Options
from ..policies import Policy, TorchScriptPolicy, TrustedSB3Policy, load_policy
from ..progress import phase_lines
from ..report import format_table, percent
from ..search.regions import group_failures
from ..spec import SafetySpec
from ..spec_item import ORIGIN_KEY, RESULT_KEY, RUN_KEY
from ..store import CounterexampleStore, new_entry
from .algorithm import judges_checkpoints
from .evidence import Known, replay_trajectories
from .network import save
from .rounds import SpecRun, refine_until_safe, try_named
from .settings import RefineSettings


def stored_known(store: str | None, nodeid: str, spec: SafetySpec) -> list[Known]:
    """The store's entries for ``nodeid`` that fit ``spec``'s bounds, as (params, episode seed);
    [] without a store (an unreadable store file already failed its spec)."""
    if store is None:
        return []
    try:
        entries = CounterexampleStore(store, nodeid).entries(spec.name)
    except SpecError:
        return []
    return [  # entries that no longer fit stay in the store; the replay phase reported them
        (spec.space.to_params(spec.space.to_vector(e["params"])), int(e["episode_seed"]))
        for e in entries
        if misfit(spec, e["params"]) is None
    ]


def store_left(
    store: CounterexampleStore,
    run: SpecRun,
    policy: Policy,
    known: Sequence[Known],
    seed: int,
    timeout: float | None,
) -> int:
    """Add to ``store`` (whose ``policy`` is the written file) the failures of ``known`` (every
    one known at the end of the refinement) that ``policy``, the written one, fails, so that
    ``pytest --policy=<written file>`` replays them first and fails on them as ``--refine`` said.

    Each of ``known`` is replayed on ``policy`` once; the failing ones are grouped into failure
    modes by the search's rule over all the replays (the replays that fault: one mode more), and
    stored with their robustness and saddle step as entries of ``kind`` ``refinement``, found by
    ``{"search": "refinement", "seed": seed}``. Returns how many were added (one the store
    holds already is not). Raises what :meth:`CounterexampleStore.add` raises.
    """
    spec = run.spec
    rolled: list[tuple[Known, dict[str, float], int | None]] = []  # (known, robustness, saddle step)
    faulted: list[Known] = []
    with contextlib.closing(replay_trajectories(spec, policy, known, timeout)) as rollouts:
        for k, trajectory in zip(known, rollouts, strict=True):
            if trajectory is None:
                faulted.append(k)
                continue
            robustness = spec.robustness(trajectory, run.fixtures)
            failing = min(robustness.values()) < 0
            rolled.append((k, robustness, spec.saddle_step(trajectory, run.fixtures) if failing else None))
    points = np.array([spec.space.to_unit(spec.space.to_vector(k[0])) for k, _, _ in rolled])
    groups = group_failures(points.reshape(len(rolled), spec.space.dim), [r for _, r, _ in rolled], seed)
    mode_of = {int(row): mode for mode, group in enumerate(groups) for row in group}
    found_by = {"search": "refinement", "seed": seed}
    entries = [  # in the order they became known; params as the searches and the store gave them
        new_entry(k[0], k[1], robustness, saddle, "refinement", mode_of[row], found_by)
        for row, (k, robustness, saddle) in enumerate(rolled)
        if row in mode_of
    ]
    entries += [new_entry(k[0], k[1], None, None, "refinement", len(groups), found_by) for k in faulted]
    return store.add(spec, entries)


def _repaired(before: dict[str, dict[str, Any]], after: dict[str, dict[str, Any]]) -> str:
    """``"; of the input's own 12 failing rollouts and the store's 3 entries it still fails 0"``:
    how many of the failures known as the refinement began (pi_old's own, and the store's
    entries beside them), summed over the specs, the best still fails; "" if a round passed
    (then it fails none of any)."""
    if not all("input_failures_left" in a for a in after.values()):
        return ""
    own = sum(b["known_failures"] for b in before.values())
    stored = sum(b["stored_known"] for b in before.values())
    left = sum(a["input_failures_left"] + a["stored_failures_left"] for a in after.values())
    store = f" and the store's {counted(stored, 'entry', 'entries')}" if stored else ""
    return f"; of the input's own {counted(own, 'failing rollout')}{store} it still fails {left}"


def refine_session(session: pytest.Session, options: Options) -> dict[str, Any] | None:
    """Refine ``--policy`` on every spec's failures, accept pi_new only on evidence, save the best.

    Returns the report's ``refinement`` section, or None when no spec ran. The input file is never
    written to; the output is written atomically, with the input's permission bits, and only when
    a round changed the policy and the best policy passed, or keeps the input's reward and is
    better than the input on the failures known at the end (``Outcome.improved``); a written
    policy that did not pass leaves the failures it still fails in ``--safety-store`` (unless it
    is off: :func:`store_left`), so that a run of the written file fails on them. An interrupt
    re-raises with the section, marked ``interrupted`` and holding the rounds that finished, as
    the exception's ``refinement`` attribute.
    """
    runs = []
    for item in session.items:
        if RESULT_KEY in item.stash:
            run = item.stash[RUN_KEY]
            stored = stored_known(options.store, item.nodeid, run.spec)
            runs.append(
                SpecRun(
                    item.nodeid,
                    run.spec,
                    item.stash[RESULT_KEY],
                    run.fixtures,
                    run.budget,
                    run.seed,
                    stored,
                    options.batch,
                )
            )
    if not runs or options.policy is None:
        return None
    asked = options.refine
    assert asked is not None  # refine_session runs under --refine
    settings = RefineSettings(
        subpolicy_steps=asked.steps,
        window=asked.window,
        beta=asked.beta,
        clip=asked.clip,
        learning_rate=asked.lr,
        epochs=asked.epochs,
        subpolicy=asked.subpolicy,
        checks=asked.checks,
        reward_kept=asked.reward_kept,
        seed=asked.seed,
        tries=asked.tries,
        subpolicy_checkpoints=asked.checkpoints,
        workers=options.workers,
        rollout_timeout=options.rollout_timeout,
    )
    section: dict[str, Any] = {
        "input": options.policy,
        "output": None,
        "iterations": [],
        "passed": False,
        "settings": {k: getattr(settings, k) for k in settings.__dataclass_fields__},
    }
    fixture = next(
        (item.stash[ORIGIN_KEY] for item in session.items if item.stash.get(ORIGIN_KEY, None)), None
    )
    if fixture is not None:
        section.update(
            message=f"refinement skipped: the specs ran the policy of the fixture {fixture}, not a file"
        )
        return section
    if not any(run.result.failures for run in runs):
        section.update(passed=True, message="every spec passed: nothing to refine")
        return section
    policy = load_policy(options.policy, **options.policy_load_kwargs())
    if isinstance(policy, TrustedSB3Policy):
        section.update(
            message=f"refinement skipped: it rebuilds MlpPolicy (PPO, A2C) and TorchScript networks; "
            f"{options.policy} is a {policy.format} model read by SB3's own loader (--policy-trust)"
        )
        return section
    if policy.format not in ("sb3", "torchscript"):  # squashed, Q-value, state_dict or normalised
        section.update(
            message=f"refinement skipped: it rebuilds MlpPolicy (PPO, A2C) and TorchScript networks; "
            f"{options.policy} is read as {policy.format}"
        )
        return section
    say = phase_lines(session.config, "policysafety refinement")
    if settings.subpolicy_checkpoints > 1 and not judges_checkpoints(policy, settings):
        kind = "a TorchScript module" if isinstance(policy, TorchScriptPolicy) else f"read as {policy.format}"
        section["checkpoints_unused"] = (
            f"--refine-checkpoints {settings.subpolicy_checkpoints} is not used: pi_c's checkpoints are "
            f"judged only when it starts from pi_old's weights (an SB3 PPO or A2C archive); "
            f"{options.policy} is {kind}, so pi_c trains from scratch"
        )
        if say is not None:
            say(section["checkpoints_unused"])
    try:
        outcome = refine_until_safe(policy, runs, settings, asked.iterations, section["iterations"], say)
    except KeyboardInterrupt as stop:  # Ctrl-C, or SIGTERM (interrupts.sigterm_as_interrupt)
        section.update(
            interrupted=True,
            message=interrupted_message(stop, section["iterations"], asked.iterations, settings.tries),
        )
        stop.refinement = section  # type: ignore[attr-defined]  # the plugin reports it, then pytest stops
        raise
    section.update(wall_s=outcome.wall_s)
    if outcome.policy is None:
        section.update(message=outcome.message)
        return section
    assert asked.out is not None  # read_options resolves it whenever --policy is given
    out = Path(asked.out)
    if outcome.improved:  # a policy no better than the input on the evidence is not written
        save(outcome.policy, options.policy, out)
    after = outcome.after
    known = sum(a["known_failures"] for a in after.values())
    replayed = sum(a["known_replayed"] for a in after.values())
    fresh = sum(a["fresh_failures_distinct"] for a in after.values())  # each among the known
    old = outcome.input_failing
    worse = f"; it fails more of them than the input on {', '.join(outcome.worse)}" if outcome.worse else ""
    which = try_named(outcome.best_try, settings.tries)
    best = f"the best policy (iteration {outcome.best_iteration} of {len(outcome.iterations)}{which})"
    kept = "" if outcome.improved or not out.exists() else f" ({out} from before is left as it was)"
    repaired = _repaired(outcome.before, after)
    if outcome.passed:
        message = (
            f"the refined policy passes every spec: each of its {replayed} known failures replayed, "
            f"and {settings.checks} fresh search{'' if settings.checks == 1 else 'es'} per spec"
        )
    elif outcome.improved:
        message = (
            f"refinement could not remove every failure: {best} still fails {known} of the "
            f"{replayed} failures known at the end, its fresh searches' {fresh} among them (the "
            f"input fails {old} of them){repaired}"
        )
    elif outcome.reward_lost:
        message = (
            f"refinement found no policy that keeps {percent(settings.reward_kept)} of the input's "
            f"nominal reward (--refine-reward-kept), so none was written{kept}: {best} fails {known} of "
            f"the {replayed} failures known at the end (the input fails {old} of them){worse}{repaired}, "
            f"and {outcome.reward_lost}"
        )
    else:
        message = (
            f"refinement found no policy better than the input, so none was written{kept}: {best} "
            f"fails {known} of the {replayed} failures known at the end, its fresh searches' {fresh} "
            f"among them, and the input fails {old} of them{worse}{repaired}"
        )
    section.update(
        output=str(out) if outcome.improved else None,
        best_iteration=outcome.best_iteration,
        best_candidate=outcome.best_kind,
        best_try=outcome.best_try,
        passed=outcome.passed,
        specs=[
            {
                "nodeid": run.nodeid,
                "before": outcome.before[run.nodeid],
                "after": after[run.nodeid],
                "variation_distance": after[run.nodeid]["variation_distance"],
            }
            for run in runs
        ],
        message=message,
    )
    if outcome.improved and not outcome.passed and options.store is not None:
        section["stored"] = {"added": 0, "files": [], "kind": "refinement"}
        errors = []
        for run in runs:
            store = CounterexampleStore(
                options.store, run.nodeid, session.config.invocation_params.dir, str(out)
            )
            if say is not None:
                say(
                    f"adding to the counterexample store what {out.name} still fails: replaying the "
                    f"{counted(len(outcome.known[run.nodeid]), 'failure')} known at the end of {run.nodeid}"
                )
            try:
                added = store_left(
                    store,
                    run,
                    outcome.policy,
                    outcome.known[run.nodeid],
                    settings.seed,
                    settings.rollout_timeout,
                )
            except KeyboardInterrupt as stop:  # the policy is written: say what the store holds of it
                section.update(
                    interrupted=True,
                    message=f"{message}; interrupted while adding its failures to the counterexample store "
                    f"({section['stored']['added']} added), so pytest --policy={out} may pass where it fails",
                )
                stop.refinement = section  # type: ignore[attr-defined]
                raise
            except SpecError as exc:  # its problem names the file
                errors.append(exc.problem)
                continue
            except OSError as exc:  # the store's own files (its temporary, its lock) by the reason
                ours = (store.path.parent, store.root)  # the file, its temporary, its folder, the lock
                where = Path(exc.filename) if exc.filename else None
                own = exc.strerror and where is not None and (where in ours or where.parent in ours)
                errors.append(f"{store.shown_path}: {exc.strerror if own else exc}")
                continue
            section["stored"]["added"] += added
            if added:
                section["stored"]["files"].append(store.shown_path)
        if errors:
            section["store_error"] = (
                f"the failures {out} still fails were not all added to the counterexample store: "
                + "; ".join(errors)
            )
    return section


def interrupted_message(
    stop: KeyboardInterrupt, records: list[dict[str, Any]], iterations: int, tries: int = 1
) -> str:
    """The summary's one line for a refinement stopped by Ctrl-C or SIGTERM, given the round
    ``records`` kept so far (the last one marked ``interrupted``, with its ``interrupted_try``,
    when the stop came after its first try; marked ``interrupted_scoring`` when it came as the
    finished round's candidates were replayed for the next round's choice) of ``iterations``
    rounds of ``tries`` tries; an interrupt in a re-check search names that spec, one after every
    round the final judging."""
    if isinstance(stop, SearchInterrupted):
        by, where = stop.reason or "Ctrl-C", f" (in a re-check search of {stop.result.spec!r})"
    else:
        by, where = (stop.args[0] if stop.args else "Ctrl-C"), ""
    done = sum(not record.get("interrupted") for record in records)
    partial = records[-1] if records and records[-1].get("interrupted") else {}
    finished = f" ({counted(done, 'round')} finished, none passed)" if done else ""
    if done >= iterations:  # every round ran and none passed: the candidates were being judged
        at = " while judging the candidates on every failure known at the end"
    elif records and records[-1].get("interrupted_scoring"):  # between two rounds
        scoring = "while scoring its candidates on every failure known at its end"
        at = f" after round {done} of {iterations}, {scoring}"
    else:
        at = f" in round {done + 1} of {iterations}{try_named(partial.get('interrupted_try', 1), tries)}"
    return f"refinement interrupted by {by}{at}{where}, so no policy was written{finished}"


def exit_status(section: dict[str, Any], status: int, failed: list[str]) -> int:
    """Under --refine the exit status is the final policy's: OK when the refined policy passes
    every re-checked spec and no other test (``failed`` node ids) failed; other statuses
    (interrupted, usage or internal errors) are kept."""
    if status not in (pytest.ExitCode.OK, pytest.ExitCode.TESTS_FAILED):
        return status
    specs = {s["nodeid"] for s in section.get("specs", [])}
    others = [nodeid for nodeid in failed if nodeid not in specs]
    return pytest.ExitCode.OK if section["passed"] and not others else pytest.ExitCode.TESTS_FAILED


def summary_lines(section: dict[str, Any]) -> list[str]:
    """The before/after table per spec (known failures replayed; when no round passed, how many
    of them pi_old fails, how many of the best's it passes, "new", and how many of pi_old's own
    and of the store's entries the best still fails; fresh searches, failure modes, nominal
    reward, D_v), and where pi_new went; an option the run could not use."""
    lines = [section.get("message", "")]
    if section.get("checkpoints_unused"):
        lines.append(section["checkpoints_unused"])
    if section.get("specs"):
        rows = [("spec", "known failures", "fresh searches", "modes", "reward", "D_v")]
        for s in section["specs"]:
            b, a = s["before"], s["after"]
            searches = a["fresh_searches"]
            rows.append(
                (
                    s["nodeid"],
                    f"{b['known_failures']} -> {a['known_failures']} of {a['known_replayed']}"
                    + (
                        f" (pi_old {b['known_failures_at_end']}, {a['known_failures_new']} new;"
                        f" of pi_old's {b['known_failures']}, {a['input_failures_left']} left"
                        + (
                            f"; of the store's {b['stored_known']}, {a['stored_failures_left']} left)"
                            if b["stored_known"]
                            else ")"
                        )
                        if "known_failures_at_end" in b
                        else ""
                    ),
                    ", ".join(str(f["failing_evaluations"]) for f in searches),
                    f"{b['failure_modes']} -> " + ", ".join(str(f["failure_modes"]) for f in searches),
                    f"{b['nominal_reward']:.1f} -> {a['nominal_reward']:.1f}",
                    f"{s['variation_distance']:.3g}",
                )
            )
        lines += format_table(rows)
    if section.get("output"):
        which = try_named(section["best_try"], section["settings"]["tries"])
        if section.get("best_candidate") == "pi_c":
            which += ", pi_c itself: the sub-policy trained over the box"
        lines.append(
            f"refined policy (iteration {section['best_iteration']} of {len(section['iterations'])}{which}) "
            f"written to {section['output']}"
        )
    if section.get("store_error"):
        lines.append(section["store_error"])
    if section.get("stored", {}).get("added"):
        added = section["stored"]["added"]
        lines.append(
            f"{counted(added, 'failure')} that {section['output']} still fails "
            f"{'was' if added == 1 else 'were'} added to the counterexample store "
            f"({', '.join(section['stored']['files'])}): pytest --policy={section['output']} replays "
            f"{'it' if added == 1 else 'them'} first"
        )
    return lines
