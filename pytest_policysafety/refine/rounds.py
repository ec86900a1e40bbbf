"""Refinement rounds until pi_new passes on evidence: each round refines its input
(:func:`refine_policy`), re-checks every candidate on the known failures and fresh searches, and
chooses the next round's input; when no round passes, every candidate is judged on every failure
known at the end and the best is returned."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..falsify import find_counterexamples
from ..notes import counted
from ..policies import Policy
from ..result import Counterexample, SpecResult
from ..search import DEFAULT_BATCH
from ..spec import SafetySpec
from .algorithm import Refinement, SpecFailures, refine_policy
from .evidence import (
    Known,
    known_key,
    known_of,
    merge_known,
    nominal_states_and_reward,
    paired_distance,
    replay_known,
    reward_shortfall,
)
from .settings import RECHECK_SEED_STRIDE, TRY_SEED_STRIDE, RefineSettings


@dataclass(frozen=True)
class SpecRun:
    """A spec's first run against pi_old: its result, fixtures, budget and seed; ``stored``:
    the counterexample store's entries for it (params, episode seed) that fit its bounds;
    ``batch``: BO's batch, which the re-check searches use too."""

    nodeid: str
    spec: SafetySpec
    result: SpecResult
    fixtures: Mapping[str, Any] | None
    budget: int
    seed: int
    stored: Sequence[Known] = ()
    batch: int = DEFAULT_BATCH


@dataclass
class Outcome:
    """The best policy of :func:`refine_until_safe` and every iteration's figures.

    ``policy`` is None when no round changed the policy (no corrected trajectory in any round):
    there is nothing to write, and ``message`` says why. ``passed``: the best round's pi_new
    passed every known failure and every fresh search of every spec, and kept
    ``RefineSettings.reward_kept`` of pi_old's nominal reward on each. ``failing``: how many of
    the failures known at the end it fails (pi_old's, the store's and every round's searches'),
    0 when it passed. ``reward_lost``: why the best's nominal reward is under that line, "" when it
    is not (it is under it only when every candidate's is; such a best is not written).
    """

    policy: Policy | None
    best_iteration: int | None
    passed: bool
    failing: int
    before: dict[str, dict[str, Any]]
    after: dict[str, dict[str, Any]]
    iterations: list[dict[str, Any]]
    wall_s: float
    message: str = ""
    #: "pi_new", or "pi_c" when the best candidate is box mode's pi_c itself.
    best_kind: str = "pi_new"
    reward_lost: str = ""
    #: The best's try within its round, 1-based (``RefineSettings.tries``); None when no policy.
    best_try: int | None = None
    #: Per spec, every failure known at the end (params, episode seed: pi_old's, the store's,
    #: every round's searches'), in the order they became known; ``after``'s counts are of them.
    known: dict[str, list[Known]] = field(default_factory=dict)

    @property
    def input_failing(self) -> int:
        """How many of the failures known at the end pi_old fails, when no round passed (0 else)."""
        return sum(b.get("known_failures_at_end", 0) for b in self.before.values())

    @property
    def worse(self) -> tuple[str, ...]:
        """The specs of which the best fails more known failures than pi_old (none if it passed)."""
        if self.passed:
            return ()
        old = {n: b.get("known_failures_at_end", 0) for n, b in self.before.items()}
        return tuple(n for n, f in self.after.items() if f["known_failures"] > old[n])

    @property
    def improved(self) -> bool:
        """The best passed, or keeps pi_old's reward (``reward_lost`` is "") and fails fewer of
        the failures known at the end than pi_old in total and no more of any spec's: else it is
        no refinement of pi_old on the evidence, and ``pytest --refine`` does not write it."""
        return self.passed or (
            self.policy is not None
            and not self.reward_lost
            and not self.worse
            and self.failing < self.input_failing
        )


def _search_figures(result: SpecResult) -> dict[str, Any]:
    return {
        "seed": result.seed,
        "batch": result.batch,
        "evaluations": len(result.evaluations),
        "failing_evaluations": len(result.failures),
        "failure_modes": len(result.failure_modes),
    }


def _unchanged_reason(refined: Refinement, settings: RefineSettings) -> str:
    if not refined.starts:
        return "no failure has a state before its saddle step to correct from (each fails at reset)"
    return (
        f"no corrected trajectory: pi_c found no safe continuation from the {settings.window} "
        f"states before the saddle step of any of the {refined.starts} failures"
    )


#: After rounds that corrected nothing, pi_c's steps double up to this many times the setting's.
MAX_STEP_GROWTH = 8


def try_seed(seed: int, iteration: int, attempt: int) -> int:
    """The refinement seed of round ``iteration``'s try ``attempt`` (0-based): ``seed +
    iteration`` for the first, as with one try per round, and ``TRY_SEED_STRIDE`` further on for
    each next one, so that no two tries of a run share a seed."""
    return seed + iteration + TRY_SEED_STRIDE * attempt


@dataclass
class _Evidence:
    """What a refinement's candidates are judged on, growing as its searches find more: per spec
    (nodeid), every failure found so far (``failures``: with trajectories, which the next round
    refines on) and every known failure (``known``: params and episode seed; pi_old's, the
    store's, the searches'), and pi_old's figures (``before``). ``say`` hears the phase lines."""

    original: Policy
    runs: Sequence[SpecRun]
    settings: RefineSettings
    iterations: int
    say: Callable[[str], None]
    failures: dict[str, list[Counterexample]] = field(init=False)
    known: dict[str, list[Known]] = field(init=False)
    before: dict[str, dict[str, Any]] = field(init=False)

    def __post_init__(self) -> None:
        self.failures = {run.nodeid: list(run.result.failures) for run in self.runs}
        self.known = {}
        for run in self.runs:
            self.known[run.nodeid] = known_of(run.result.failures)
            merge_known(self.known[run.nodeid], run.stored)
        self.before = {
            run.nodeid: {
                "known_failures": len(run.result.failures),
                # the store's entries known beside them (those not among pi_old's own)
                "stored_known": len(self.known[run.nodeid]) - len(run.result.failures),
                "failing_evaluations": len(run.result.failures),
                "failure_modes": len(run.result.failure_modes),
                "evaluations": len(run.result.evaluations),
                "seed": run.result.seed,
                "nominal_reward": self.reward(run.spec, self.original),
            }
            for run in self.runs
        }

    def reward(self, spec: SafetySpec, policy: Policy) -> float:
        """``policy``'s nominal reward on ``spec``: the mean return of the settings' nominal
        episodes, reset seeds 0, 1, ... (the same for every policy)."""
        return nominal_states_and_reward(spec, policy, self.settings.reward_rollouts, 0)[1]

    def check(
        self,
        kind: str,
        policy: Policy,
        iteration: int,
        record: dict[str, Any],
        rewards: Mapping[str, float] | None = None,
        attempt: int = 0,
    ) -> _Candidate:
        """Replay the known failures on ``policy`` and run the round's fresh searches of it;
        its figures go into ``record``. ``rewards``: its nominal reward per spec, if known;
        ``attempt``: the round's try it came from (0 for the first)."""
        checking = time.perf_counter()
        where = _round_named(iteration, self.iterations, attempt, self.settings.tries)
        replaying = counted(sum(len(self.known[run.nodeid]) for run in self.runs), "known failure")
        fresh_searches = counted(self.settings.checks, "fresh search", "fresh searches")
        self.say(f"{where}: re-checking {kind}: {replaying} replayed, {fresh_searches} per spec")
        candidate = _Candidate(iteration, policy, record, {}, kind, attempt=attempt)
        for run in self.runs:
            # every failure known as the check begins, the round's earlier candidates' finds included
            failed = replay_known(
                run.spec, policy, self.known[run.nodeid], run.fixtures, self.settings.rollout_timeout
            )
            candidate.failed[run.nodeid] = list(failed)
            searches, fresh = [], []
            for index in range(self.settings.checks):
                # a fresh search seed, in the same world (reset seed) the failures were found in
                search = find_counterexamples(
                    run.spec,
                    policy,
                    budget=run.budget,
                    search=run.result.search,
                    batch=run.batch,
                    seed=run.seed + RECHECK_SEED_STRIDE * iteration + index,
                    fixtures=run.fixtures,
                    episode_seed=run.seed,
                    workers=self.settings.workers,
                    rollout_timeout=self.settings.rollout_timeout,
                )
                searches.append(_search_figures(search))
                self.failures[run.nodeid].extend(search.failures)  # nothing found is lost
                fresh += known_of(search.failures)
            found = {known_key(k) for k in fresh}
            merge_known(self.known[run.nodeid], fresh)  # the next candidate's check replays them
            distance = paired_distance(
                run.spec, self.original, policy, run.result.failures, self.settings.paired_rollouts, 0
            )
            nominal = rewards[run.nodeid] if rewards else self.reward(run.spec, policy)
            lost = reward_shortfall({run.nodeid: nominal}, self.before, self.settings.reward_kept, "its")
            candidate.reward_lost = candidate.reward_lost or lost
            safe = not any(failed) and not any(f["failing_evaluations"] for f in searches)
            candidate.after[run.nodeid] = {
                "known_replayed": len(failed),
                "known_failures": sum(failed),
                "fresh_searches": searches,
                "failing_evaluations": sum(f["failing_evaluations"] for f in searches),
                # distinct (params, seed): the searches may evaluate a point more than once
                "fresh_failures_distinct": len(found),
                "passed": safe and not lost,  # a round's pass keeps the reward too
                "nominal_reward": nominal,
                "variation_distance": distance,
                "keeps_reward": not lost,
            }
        candidate.reward = float(np.mean([f["nominal_reward"] for f in candidate.after.values()]))
        if candidate.reward_lost:
            record["reward_lost"] = candidate.reward_lost
        self.say(f"{where}: {_verdict(kind, candidate, self.settings.checks)}")
        record.update(
            passed=candidate.passed,
            known_failures=candidate.known_failing,
            failing_evaluations=candidate.fresh_failing,
            specs=candidate.after,
            recheck_s=time.perf_counter() - checking,
        )
        return candidate

    def refine_once(
        self,
        current: Policy,
        groups: Sequence[SpecFailures],
        iteration: int,
        attempt: int,
        steps: int,
        refined_from: Mapping[str, Any] | None,
    ) -> tuple[Refinement, dict[str, Any], list[_Candidate]]:
        """Round ``iteration``'s try ``attempt`` (0-based): refine ``current`` (named by
        ``refined_from``, None for pi_old) on ``groups`` with pi_c trained ``steps`` steps, then
        check pi_new, and in box mode pi_c if pi_new did not pass and pi_c keeps the reward.
        Returns the refinement, the try's figures (``unchanged`` says why when it corrected
        nothing; then no candidate) and its candidates, in order."""
        where = _round_named(iteration, self.iterations, attempt, self.settings.tries)
        name = "pi_old" if refined_from is None else _candidate_named(refined_from)
        grown = ", more than --refine-steps after a round that corrected nothing"
        self.say(
            f"{where}: refining {name} on "
            f"{counted(sum(len(g.failures) for g in groups), 'failing rollout')} "
            f"(pi_c: {steps} steps{grown if steps != self.settings.subpolicy_steps else ''})"
        )
        refined = refine_policy(
            current,
            groups,
            dataclasses.replace(
                self.settings, seed=try_seed(self.settings.seed, iteration, attempt), subpolicy_steps=steps
            ),
        )
        figures: dict[str, Any] = {
            "iteration": iteration,
            "refined_from": refined_from,
            "subpolicy_steps": refined.subpolicy_steps,
            "subpolicy_ppo": refined.subpolicy_ppo,
            "corrected_trajectories": refined.corrected_trajectories,
            "corrected_states": refined.corrected_states,
            "correction_epochs": int(refined.stats.get("epochs", 0)),
            "correction_kept_epoch": refined.stats.get("best_epoch"),
            "correction_failing": refined.stats.get("failing"),
            "subpolicy_s": refined.subpolicy_s,
            "correction_s": refined.correction_s,
            "wall_s": refined.wall_s,
        }
        if refined.subpolicy_checkpoints:
            figures["subpolicy_checkpoints"] = refined.subpolicy_checkpoints
            self.say(f"{where}: {_checkpoint_kept(refined.subpolicy_checkpoints)}")
        if attempt:
            figures["try"] = attempt + 1
        if not refined.corrected_trajectories:  # pi_new is pi_old: nothing to re-check
            figures.update(passed=False, unchanged=_unchanged_reason(refined, self.settings))
            self.say(f"{where}: pi_new unchanged: {figures['unchanged']}")
            return refined, figures, []
        tried = [self.check("pi_new", refined.policy, iteration, figures, attempt=attempt)]
        pi_c = refined.subpolicy_policy
        if not tried[0].passed and pi_c is not None:
            rewards = {run.nodeid: self.reward(run.spec, pi_c) for run in self.runs}
            why = reward_shortfall(rewards, self.before, self.settings.reward_kept, "pi_c's")
            figures["pi_c"] = {"passed": False, "skipped": why} if why else {}
            if why:
                self.say(f"{where}: pi_c not re-checked: {why}")
            else:
                tried.append(self.check("pi_c", pi_c, iteration, figures["pi_c"], rewards, attempt))
        figures["wall_s"] = (
            refined.wall_s + figures["recheck_s"] + figures.get("pi_c", {}).get("recheck_s", 0.0)
        )
        return refined, figures, tried


def refine_until_safe(
    original: Policy,
    runs: Sequence[SpecRun],
    settings: RefineSettings,
    iterations: int,
    records: list[dict[str, Any]] | None = None,
    progress: Callable[[str], None] | None = None,
) -> Outcome:
    """Refine, then accept pi_new only on evidence; repeat from pi_new (from the round's input if
    no candidate of the round kept the reward) on every failure found so far until a round
    passes or ``iterations`` are spent.

    A round passes when, for every spec, pi_new (a) passes every known failure, replayed: every
    failing rollout of pi_old, the store's entries and every failure a search found before its
    check began (the earlier rounds', and those of the round's earlier candidates), (b) passes
    ``settings.checks`` fresh searches in the same world (reset seed) with distinct seeds, and (c)
    keeps ``settings.reward_kept`` of pi_old's nominal reward
    (:func:`reward_shortfall`). A round that corrected nothing (pi_new is its pi_old) is not
    re-checked and is no candidate, and the next round trains pi_c for twice its steps (at most
    ``MAX_STEP_GROWTH`` times ``settings.subpolicy_steps``).

    In box mode pi_c itself (trained from pi_old's weights) is a second candidate of a round whose
    pi_new did not pass: when its nominal reward keeps ``settings.reward_kept`` of pi_old's on
    every spec, it is checked on the same evidence (the same search seeds), and the round passes
    if it does; the next round refines the one of the two that failed less, of those that keep
    the reward (if neither does, it refines the round's own input again, with its own seed).
    Each round's record names its input in ``refined_from``: ``None`` for pi_old, else the
    round and kind of the candidate (and its try, when not the round's first). The round's
    candidates are compared on the same evidence: each is replayed on the failures found since
    its check began (its own searches' and its round's later checks'), so that every one is
    scored on all the failures known at the round's end (its record's
    ``known_failures_at_round_end``).

    With ``settings.tries`` N > 1 a round refines its input N times on the same failures, each
    with its own seed (:func:`try_seed`; the first try is the one-try round), and checks each
    try's candidates (the same search seeds, every failure known as the check begins) until one
    passes; the next round refines the least failing of all of them, as above, and
    every one is judged at the end. The round's record is its first try's, with the others'
    (their ``try``, 2 to N) under ``tries`` and the round's whole cost in ``round_wall_s``; a
    round changed nothing only if none of its tries did.

    The best candidate is the one that passed; when none did, every candidate is judged on the
    same evidence: it is also replayed on the failures the later rounds' searches found, so each
    is scored on every failure known at the end (its own fresh-search failures among them), and
    the fewest failing wins among those that keep the reward (among all, if none does: then the
    outcome's ``reward_lost`` says why), then the highest nominal reward, then the earlier round,
    then pi_new before pi_c. The best's ``known_replayed``/``known_failures`` are then those of
    that whole set, each round's record carries its ``known_failures_at_end``, and so does
    ``before`` for pi_old (replayed on the same set), the best's ``known_failures_new``
    counts those of its failing ones that pi_old passes, its ``input_failures_left`` those
    of pi_old's own failing rollouts (its first search's) it still fails, and its
    ``stored_failures_left`` those of the store's entries (``before``'s ``stored_known``, the
    ones not among pi_old's own); the outcome is
    ``improved`` only if the best keeps the reward and fails fewer of them than pi_old in total,
    and no more of any spec's.

    Each round's record is appended to ``records`` (a new list by default) once the round is
    done, so a caller that is interrupted keeps the rounds that finished; an interrupt inside a
    round whose first try finished appends that round's finished tries too, marked
    ``"interrupted": true`` (the try in progress is dropped). ``progress(text)``, if given, hears
    one line as each phase begins or ends (a try's refinement, a candidate's re-check).
    """
    started = time.perf_counter()
    evidence = _Evidence(original, runs, settings, iterations, progress or (lambda text: None))
    say = evidence.say
    failures, known, before = evidence.failures, evidence.known, evidence.before

    records = [] if records is None else records
    current, reasons, steps = original, [], settings.subpolicy_steps
    refined_from: dict[str, Any] | None = None  # None: pi_old itself
    candidates: list[_Candidate] = []
    for iteration in range(1, iterations + 1):
        groups = [  # a copy: every try refines on the failures known at the round's start
            SpecFailures(run.spec, list(failures[run.nodeid]), run.fixtures)
            for run in runs
            if failures[run.nodeid]
        ]
        round_: list[_Candidate] = []
        done: list[dict[str, Any]] = []  # the figures of the round's finished tries
        try:
            for attempt in range(settings.tries):
                refined, figures, tried = evidence.refine_once(
                    current, groups, iteration, attempt, steps, refined_from
                )
                if "unchanged" in figures:
                    reasons.append(figures["unchanged"])
                done.append(figures)
                round_ += tried
                if any(c.passed for c in tried):
                    break
        except KeyboardInterrupt:  # keep the finished tries of the round: the caller reports them
            if done:  # the loop reached try ``attempt``, the one in progress
                records.append(_round_record(done, settings.tries))
                records[-1].update(interrupted=True, interrupted_try=attempt + 1)
            raise
        else:
            records.append(_round_record(done, settings.tries))
        if not round_:  # no try corrected anything (a try that did has a candidate)
            # pi_c found no safe continuation (every try has the round's starts): give the next one longer
            if refined.starts:
                steps = min(2 * steps, MAX_STEP_GROWTH * settings.subpolicy_steps)
            continue
        candidates += round_
        if any(c.passed for c in round_):
            break
        try:  # every candidate of the round on the same evidence: the failures known at its end
            for candidate in round_:
                _replay_unseen(candidate, runs, known, settings)
                candidate.record["known_failures_at_round_end"] = candidate.known_failing
        except KeyboardInterrupt:  # the round's tries are done and kept: say where the stop came
            records[-1]["interrupted_scoring"] = True
            raise
        kept = [c for c in round_ if not c.reward_lost]  # none: refine the same policy again
        base = min(kept, key=lambda c: (c.known_failing, -c.reward)) if kept else None
        if base is not None:
            current, refined_from = base.policy, base.reference
        if iteration < iterations:
            following = _next_round(iteration, round_, len(kept), base, refined_from)
            say(f"round {iteration} of {iterations}: {following}")
    if not candidates:
        rounds = counted(iterations, "round")  # no round had a candidate, so none ended the loop
        why = reasons[0] if len(set(reasons)) == 1 else "; ".join(dict.fromkeys(reasons))
        message = f"refinement changed nothing in {rounds}, so no policy was written: {why}"
        return Outcome(None, None, False, 0, before, {}, records, time.perf_counter() - started, message)
    passing = [c for c in candidates if c.passed]
    if passing:
        best, after = passing[0], passing[0].after
    else:  # no round passed: judge every candidate on every failure known at the end
        judged = "the one candidate" if len(candidates) == 1 else f"all {len(candidates)} candidates"
        say(f"no round passed: judging {judged} on every failure known at the end")
        best = _best_on_all_known(candidates, runs, known, settings)
        after = {}
        for run in runs:  # pi_old on the same set, so that before -> after compares like with like
            old = replay_known(run.spec, original, known[run.nodeid], run.fixtures, settings.rollout_timeout)
            before[run.nodeid]["known_failures_at_end"] = sum(old)
            new, own = best.failed[run.nodeid], before[run.nodeid]["known_failures"]
            after[run.nodeid] = {
                **best.after[run.nodeid],
                "known_replayed": len(new),
                "known_failures": sum(new),
                # of them, those pi_old passes: failures the refinement brought in
                "known_failures_new": sum(n and not o for n, o in zip(new, old, strict=True)),
                # of pi_old's own failing rollouts (the first entries): those it was asked to repair
                "input_failures_left": sum(new[:own]),
                # of the store's entries (the next ones): known before the refinement began too
                "stored_failures_left": sum(new[own : own + before[run.nodeid]["stored_known"]]),
                "passed": best.after[run.nodeid]["passed"] and not any(new),
            }
    failing = sum(f["known_failures"] for f in after.values())
    wall_s = time.perf_counter() - started
    return Outcome(
        best.policy,
        best.iteration,
        bool(passing),
        failing,
        before,
        after,
        records,
        wall_s,
        best_kind=best.kind,
        reward_lost=best.reward_lost,
        best_try=best.attempt + 1,
        known=known,
    )


def _verdict(kind: str, candidate: _Candidate, checks: int) -> str:
    """The phase line's verdict on a re-checked candidate: passes or not, its known failures
    failed and its fresh searches' failing rollouts, per spec when there are several."""
    known = candidate.known_replayed
    fresh = candidate.fresh_failing
    searches = "its fresh search" if checks == 1 else "its fresh searches"
    found = f"{searches} found {counted(fresh, 'failing rollout') if fresh else 'no failing rollouts'}"
    if candidate.passed:
        replayed = "the 1 known failure" if known == 1 else f"all {known} known failures"
        return f"{kind} passes: it passes {replayed}, and {found}"
    failing = candidate.known_failing
    text = f"{kind} does not pass: it fails {failing} of {counted(known, 'known failure')}, and {found}"
    if len(candidate.after) > 1:
        each = "; ".join(
            f"{nodeid.rpartition('::')[2]}: {f['known_failures']} of {f['known_replayed']} known, "
            f"{f['failing_evaluations']} fresh"
            for nodeid, f in candidate.after.items()
        )
        text += f" ({each})"
    return text + (f"; {candidate.reward_lost}" if candidate.reward_lost else "")


def _next_round(
    iteration: int,
    candidates: Sequence[_Candidate],
    keeping: int,
    base: _Candidate | None,
    refined_from: Mapping[str, Any] | None,
) -> str:
    """The phase line on what round ``iteration`` + 1 refines: ``base``, the least failing of the
    ``keeping`` of the round's ``candidates`` that keep the reward, on the failures known at the
    round's end (each replayed on all of them), or, with no ``base`` (none kept the reward), the
    round's own input again."""
    following = f"round {iteration + 1} refines"
    if base is None:
        again = "pi_old" if refined_from is None else _candidate_named(refined_from)
        return f"{following} {again} again: no candidate of this round keeps the reward"
    total = base.known_replayed
    text = (
        f"{following} {_candidate_named(base.reference)}: it fails {base.known_failing} of "
        f"{counted(total, 'failure')} known at the round's end"
    )
    if len(candidates) == 1:
        return text
    if keeping == len(candidates):
        return f"{text}, the fewest of the round's {len(candidates)} candidates"
    if keeping == 1:
        return f"{text}, the only one of the round's {len(candidates)} candidates that keeps the reward"
    of_them = f"the {keeping} of the round's {len(candidates)} candidates that keep the reward"
    return f"{text}, the fewest of {of_them}"


def _checkpoint_kept(judged: Sequence[Mapping[str, Any]]) -> str:
    """The phase line on which of pi_c's ``judged`` checkpoints was kept, and why."""
    (kept,) = [c for c in judged if c["kept"]]
    text = (
        f"pi_c kept at {kept['steps']:,} of {judged[-1]['steps']:,} steps: it fails {kept['failing']} of "
        f"the {counted(kept['judged'], 'failure and box draw', 'failures and box draws')} it learns from"
    )
    keeping, of = sum(c["keeps_reward"] for c in judged), len(judged)
    if not keeping:
        return f"{text}; none of the {of} checkpoints judged keeps the reward, so the last is kept"
    if keeping == of:
        return f"{text}, the fewest of the {of} checkpoints judged"
    return f"{text}, the fewest of the {keeping} of the {of} checkpoints judged that keep the reward"


def try_named(attempt: int | None, tries: int) -> str:
    """How messages name a round's try ``attempt`` (1-based) after its round: ``", try j of
    N"``, or "" with one try a round (``--refine-tries``)."""
    return f", try {attempt} of {tries}" if tries > 1 else ""


def _round_named(iteration: int, iterations: int, attempt: int, tries: int) -> str:
    """``"round k of n"`` for the try ``attempt`` (0-based) of ``tries``, as :func:`try_named`."""
    return f"round {iteration} of {iterations}{try_named(attempt + 1, tries)}"


def _candidate_named(reference: Mapping[str, Any]) -> str:
    """A ``refined_from`` reference as words: ``"round 2's pi_c"``, ``"round 1's pi_new (try 3)"``."""
    named = f"round {reference['iteration']}'s {reference['candidate']}"
    return named + (f" (try {reference['try']})" if "try" in reference else "")


def _round_record(done: list[dict[str, Any]], tries: int) -> dict[str, Any]:
    """A round's record from the figures of its finished tries (at least one): the first try's
    own dict (the candidates' figures are filled in later through it), the others under
    ``tries``, and with ``tries`` > 1 the round's whole cost in ``round_wall_s``."""
    record = done[0]
    if len(done) > 1:
        record["tries"] = done[1:]
    if tries > 1:
        record["round_wall_s"] = sum(figures["wall_s"] for figures in done)
    return record


@dataclass
class _Candidate:
    """A round's pi_new (or pi_c, ``kind``) and how it fared: ``failed[nodeid]``, whether it
    fails each known failure replayed on it (a prefix of the refinement's known list for the
    spec); ``after``: its figures per spec; ``record``: where its figures are kept."""

    iteration: int
    policy: Policy
    record: dict[str, Any]
    after: dict[str, dict[str, Any]]
    kind: str = "pi_new"
    reward: float = 0.0
    #: Why its nominal reward is under the settings' line ("" if it keeps pi_old's).
    reward_lost: str = ""
    failed: dict[str, list[bool]] = field(default_factory=dict)
    #: The round's try it came from: 0 for the first (``RefineSettings.tries``).
    attempt: int = 0

    @property
    def reference(self) -> dict[str, Any]:
        """How a round's ``refined_from`` names it: its round and kind, and its try (1-based)
        when it is not the round's first."""
        named: dict[str, Any] = {"iteration": self.iteration, "candidate": self.kind}
        return {**named, "try": self.attempt + 1} if self.attempt else named

    @property
    def known_replayed(self) -> int:
        """The known failures replayed on it so far, over every spec."""
        return sum(len(f) for f in self.failed.values())

    @property
    def known_failing(self) -> int:
        """The known failures it fails, over every spec (of those replayed on it so far)."""
        return sum(sum(f) for f in self.failed.values())

    @property
    def passed(self) -> bool:
        return all(f["passed"] for f in self.after.values())

    @property
    def fresh_failing(self) -> int:
        return sum(f["failing_evaluations"] for f in self.after.values())


def _replay_unseen(
    candidate: _Candidate,
    runs: Sequence[SpecRun],
    known: Mapping[str, Sequence[Known]],
    settings: RefineSettings,
) -> None:
    """Replay on ``candidate`` the known failures found since its check began (``known`` only
    grows, by appending), so that its ``failed`` covers every one of them, in ``known``'s order."""
    for run in runs:
        nodeid = run.nodeid
        unseen = known[nodeid][len(candidate.failed[nodeid]) :]
        candidate.failed[nodeid] += replay_known(
            run.spec, candidate.policy, unseen, run.fixtures, settings.rollout_timeout
        )


def _best_on_all_known(
    candidates: Sequence[_Candidate],
    runs: Sequence[SpecRun],
    known: Mapping[str, Sequence[Known]],
    settings: RefineSettings,
) -> _Candidate:
    """Replay on each candidate the known failures it has not met (those the later rounds'
    searches found, and its own searches'), then return the one failing fewest of them all among
    those that keep pi_old's reward, or among all if none does (then the highest nominal reward,
    then the earliest round, then pi_new). Updates each candidate's ``failed`` to the whole
    known set, and its record's ``known_failures_at_end``.
    """
    for candidate in candidates:
        _replay_unseen(candidate, runs, known, settings)
        candidate.record["known_failures_at_end"] = candidate.known_failing
    return min(
        candidates,
        key=lambda c: (
            bool(c.reward_lost),
            c.known_failing,
            -c.reward,
            c.iteration,
            c.attempt,
            c.kind != "pi_new",
        ),
    )
