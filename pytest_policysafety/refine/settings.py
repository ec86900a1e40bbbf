"""The refinement's knobs and their defaults: cheap to import (the options table reads them)."""

from __future__ import annotations

from dataclasses import dataclass

#: The correction's learning rate for each ``subpolicy`` when ``learning_rate`` is None: the
#: small one was chosen on the windows' pi_c (docs/refinement.md), the large one on pi_c
#: trained over the box, whose stop rule also counts box draws.
CORRECTION_LEARNING_RATES = {"windows": 3e-5, "box": 1e-3}

#: A round's fresh searches use seeds run seed + this x iteration + 0, 1, ..., checks - 1, so
#: ``checks`` may be at most this many without two rounds sharing a seed.
RECHECK_SEED_STRIDE = 1000

#: A round's try j (0-based) refines with seed N + iteration + this x j (``tries``), so two tries
#: of a run share no seed unless it has more rounds than this.
TRY_SEED_STRIDE = 1_000_000

#: Most refinements per round (``tries``).
MAX_TRIES = 100

#: Most of pi_c's checkpoints judged (``subpolicy_checkpoints``): each costs a replay of the
#: failures and box draws and the nominal episodes.
MAX_CHECKPOINTS = 100


@dataclass(frozen=True)
class RefineSettings:
    """Knobs of the refinement, with the defaults used in ``docs/refinement.md``.

    beta: weight of the spec penalty in pi_c's reward, per typical violation.
    window: states before each saddle point that pi_c may start from.
    subpolicy_steps: PPO environment steps for pi_c.
    init: "old" starts pi_c from pi_old's actor weights (SB3 policies), "fresh" from scratch.
    subpolicy: where pi_c learns. "windows" (the paper's): episodes that start in the windows
        before the failures' saddle steps, SB3's PPO defaults. "box": half of its episodes start
        instead at step 0 of ``box_draws`` uniform draws of each spec's box (the failures'
        world), its PPO takes the settings pi_old's SB3 PPO archive records (``trained_with``;
        the rollout is its ``n_steps`` per environment) and its first rollout trains only the
        critic; pi_c's corrected rollouts also start from ``box_corrected`` other draws, and the
        correction's stop rule also counts those of them pi_c passes that pi_theta fails.
    subpolicy_checkpoints: box mode with ``init`` "old": 1 takes pi_c at its training's end; N
        > 1 judges N evenly spaced of its updates (the last among them) on the failures it trains
        on and the ``box_corrected`` draws, replayed, with the nominal reward line of
        ``reward_kept`` against the round's input, and keeps the one failing fewest (the earliest
        on a tie) as pi_c.
    clip, learning_rate, epochs, retention: the correction (see ``correction``); ``epochs`` is
        at most how many passes it makes; ``learning_rate`` None takes
        :data:`CORRECTION_LEARNING_RATES` of ``subpolicy`` (:attr:`correction_learning_rate`).
    early_stop: end the correction after the first pass at which pi_theta passes every failure
        it is corrected on, replayed, or after ``patience`` passes in a row without fewer of them
        failing, and keep the earliest pass with the fewest failing.
    samples: actions drawn from pi_c per corrected state.
    starts_per_failure: corrected rollouts per failure, from evenly spaced pre-saddle states.
    paired_rollouts: rollouts for the variation distance.
    nominal_rollouts: pi_old's nominal episodes (reset seeds from ``seed``) whose states the
        correction's retention term holds.
    reward_rollouts: nominal episodes (reset seeds 0, 1, ..., the same for pi_old and every
        candidate) whose mean return is the nominal reward of (c) and of the reports: 30, since
        LunarLander's rare crashes make 10 too few (a candidate at 92% of pi_old's reward over
        100 episodes kept 95% over the first 10; docs/refinement.md).
    checks: fresh BO searches per spec that a round's pi_new must pass, each with its own seed.
    reward_kept: a round's candidate passes only if its nominal reward on every spec is at least
        this share of pi_old's (``old - (1 - reward_kept) * |old|``); of the candidates that do
        not pass, one that keeps it is preferred (as the next round's input and as the best),
        a round none of whose candidates keeps it is followed by one refining the same input,
        and a best that does not keep it is not written; box mode's pi_c is not re-checked
        unless it keeps it. 0: no line.
    tries: refinements of the round's input per round, each with its own seed (round k's try j,
        0-based, seed + k + ``TRY_SEED_STRIDE`` x j; the first is the one-try round's); each of
        their candidates is checked with the same search seeds, on every failure known as its
        check begins (the earlier tries' finds too), until one passes, and the next round refines
        the one failing fewest of the failures known at the round's end.
    workers: processes for the re-checks' rollouts (results do not depend on it).
    rollout_timeout: seconds one re-check rollout may take (None: no limit); a slower one is a
        fault of that re-check, as in any search.
    """

    beta: float = 10.0
    window: int = 25
    subpolicy_steps: int = 20_000
    init: str = "old"
    subpolicy: str = "windows"
    box_draws: int = 2_000
    box_corrected: int = 100
    subpolicy_checkpoints: int = 1
    clip: float = 0.2
    learning_rate: float | None = None
    epochs: int = 30
    retention: float = 1.0
    early_stop: bool = True
    patience: int = 5
    samples: int = 4
    starts_per_failure: int = 3
    paired_rollouts: int = 20
    nominal_rollouts: int = 10
    reward_rollouts: int = 30
    seed: int = 0
    checks: int = 2
    reward_kept: float = 0.95
    tries: int = 1
    workers: int = 1
    rollout_timeout: float | None = None

    @property
    def correction_learning_rate(self) -> float:
        """The correction's learning rate: ``learning_rate``, else its ``subpolicy``'s default."""
        if self.learning_rate is not None:
            return self.learning_rate
        return CORRECTION_LEARNING_RATES[self.subpolicy]
