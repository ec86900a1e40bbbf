"""Variants of the BO search on tuning seeds: the levers issue 20 and issue 18 name, measured.

Each variant patches the committed search (``pytest_policysafety.search``) for the length of its
runs: a trust-region rule, the GP's length-scale bounds or priors, the acquisition's incumbent,
the number of candidates, how a batch is chosen (``bo.choose_batch``). Rollouts to the first
failure (to the end of the batch holding it, batches of 4) on ``first_failure.py``'s problems and
``high_dim_search.py``'s ``synthetic-40d``, over the tuning seeds (100-119 by default): never the
seeds the other benchmarks report. ``failure_modes.py --variant`` runs the same variants on
planted failure modes.

    python benchmarks/search_variants.py --seeds 100-119 --variants default known-level

Writes ``benchmarks/results/search_settings/<--out>.json`` and prints a Markdown table.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import statistics
from datetime import date

import numpy as np
from examples import machine, result_path, save_json
from first_failure import first_failure
from scipy.special import erfcx, log_ndtr
from search_settings import tuning_problem
from threadpoolctl import threadpool_limits

from pytest_policysafety.search import bo, trust_region

BUDGETS = {"cartpole": 400, "styblinski-1%": 400, "styblinski-0.1%": 400, "synthetic-40d": 200}


def log_expected_improvement(mean: np.ndarray, std: np.ndarray, best: float) -> np.ndarray:
    """``log EI`` (m,), finite where EI underflows to 0: ``log sigma + log h(z)``,
    ``h(z) = phi(z) + z Phi(z)``; for ``z < -1``, ``h(z) = phi(z) (1 - t R(t))`` with ``t = -z`` and
    Mills' ratio ``R(t) = sqrt(pi / 2) erfcx(t / sqrt 2)``, and ``h(z) ~ phi(z) / t^2`` past t = 1e3."""
    std = np.maximum(std, 1e-12)
    z = (best - mean) / std
    out = np.empty_like(z)
    high = z >= -1.0
    zh = z[high]
    out[high] = np.log(np.exp(-0.5 * zh * zh) / math.sqrt(2 * math.pi) + zh * np.exp(log_ndtr(zh)))
    t = -z[~high]
    log_phi = -0.5 * t * t - 0.5 * math.log(2 * math.pi)
    tail = np.minimum(t, 1e3)
    ratio = 1.0 - tail * math.sqrt(math.pi / 2) * erfcx(tail / math.sqrt(2))
    out[~high] = log_phi + np.where(t < 1e3, np.log(np.maximum(ratio, 1e-300)), -2.0 * np.log(t))
    return out + np.log(std)


def _scaled_log_ei(known_level: bool):
    """``bo._scaled_ei`` with log EI (the same order where EI does not underflow; the scale ``s_k``
    becomes ``- log s_k``); with ``known_level`` the incumbent is at most 0 before the first failure
    too: the improvement asked for is a violation."""

    def scaled(models):
        def acquisition(u: np.ndarray) -> np.ndarray:
            scores = []
            for model, best in models:
                level = min(best, 0.0) if known_level else best
                scores.append(
                    log_expected_improvement(*model.predict(u), level) - np.log(max(model.y_scale, 1e-12))
                )
            return np.max(scores, axis=0)

        return acquisition

    return scaled


class _Patched:
    """Context manager: set attributes for the length of a variant's runs, then restore them."""

    def __init__(self, *patches: tuple[object, str, object]) -> None:
        self.patches = patches

    def __enter__(self):
        self.saved = [(obj, name, getattr(obj, name)) for obj, name, _ in self.patches]
        for obj, name, value in self.patches:
            setattr(obj, name, value)

    def __exit__(self, *exc):
        for obj, name, value in reversed(self.saved):
            setattr(obj, name, value)


def _region(
    failure_dim: float | None = None,
    weight_cap: float | None = None,
    min_length: float | None = None,
    min_failures: int | None = None,
):
    """A TrustRegion class whose halving count uses ``min(d, failure_dim)`` in place of d, whose box
    weights come from length scales clipped at ``weight_cap``, whose restart is below ``min_length``,
    and which halves after at least ``min_failures`` batches without progress."""
    base = trust_region.TrustRegion

    class Region(base):
        def __init__(self, dim: int, batch: int) -> None:
            super().__init__(dim, batch)
            if failure_dim is not None:
                self.failure_tolerance = math.ceil(max(4.0 / batch, min(dim, failure_dim) / batch))
            if min_failures is not None:
                self.failure_tolerance = max(self.failure_tolerance, min_failures)

        def bounds(self, centre, length_scales):
            if weight_cap is not None:
                length_scales = np.minimum(length_scales, weight_cap)
            return super().bounds(centre, length_scales)

        def update(self, improved: bool) -> bool:
            if min_length is None:
                return super().update(improved)
            saved = trust_region.MIN_LENGTH
            trust_region.MIN_LENGTH = min_length
            try:
                return super().update(improved)
            finally:
                trust_region.MIN_LENGTH = saved

    return Region


def _axis_moves(n: int, moved: int):
    """A TrustRegion class whose candidates include ``n`` more: the centre with ``moved`` of its
    coordinates (chosen uniformly) redrawn uniformly over the whole of [0, 1]."""
    base = trust_region.TrustRegion

    class Region(base):
        def candidates(self, centre, length_scales, count, rng):
            local = super().candidates(centre, length_scales, count, rng)
            extra = np.repeat(centre[None], n, axis=0)
            for _ in range(moved):
                extra[np.arange(n), rng.integers(self.dim, size=n)] = rng.random(n)
            return np.vstack([local, extra])

    return Region


_COMMITTED_CHOOSE_BATCH = bo.choose_batch  # before any variant patches it


def _thompson(limit: int = 1024, after_failure: bool = True):
    """A batch by Thompson sampling (TuRBO's default): ``q`` joint posterior draws of every GP
    over at most ``limit`` allowed candidates (drawn at random among them), each draw's point of
    lowest ``min_k f_k / s_k`` (distinct points). ``after_failure=False``: only before the first
    failure, the believer batch after it (the committed search's)."""
    from scipy.linalg import cholesky

    from pytest_policysafety.search import gp as gp_module

    def batch(pool, allowed, models, q, rng):
        if not after_failure and any(best <= 0 for _, best in models):
            return _COMMITTED_CHOOSE_BATCH(pool, allowed, models, q, rng)
        index = np.flatnonzero(allowed)
        if len(index) > limit:
            index = np.sort(rng.choice(index, limit, replace=False))
        if len(index) == 0:
            return [rng.random(pool.shape[1]) for _ in range(q)]
        points = pool[index]
        draws = []
        for gp, _ in models:
            mean, v = gp._cross(points)
            cov = gp.amplitude * gp_module.matern52(points, points, gp.length_scales) - v.T @ v
            cov[np.diag_indices_from(cov)] += 1e-6 * gp.amplitude
            factor = cholesky(cov, lower=True, check_finite=False)
            z = rng.standard_normal((len(index), q))
            draws.append((mean[:, None] + gp.y_scale * (factor @ z)) / max(gp.y_scale, 1e-12))
        total = np.min(draws, axis=0)  # (m, q)
        picks, taken = [], set()
        for c in range(q):
            for j in np.argsort(total[:, c], kind="stable"):
                if j not in taken:
                    taken.add(int(j))
                    picks.append(points[j])
                    break
        return picks + [rng.random(pool.shape[1]) for _ in range(q - len(picks))]

    return batch


def _with_prior(length: bool = True, amplitude: bool = True, noise: bool = True):
    """``gp.log_marginal_likelihood`` plus the log prior of Optuna 5.1's GPSampler
    (``optuna/_gp/prior.py``; inputs in the unit cube and standardised outputs there too):
    ``-(0.1 l^2 + 0.1 / l^2)`` per length scale (largest at l = 1), Gamma(2, 1) on the amplitude
    ``s^2``, Gamma(1.1, 30) on the noise ``n^2``, as Optuna adds them: densities in the
    hyperparameters themselves (no Jacobian for the log parameters both optimise in)."""
    from pytest_policysafety.search import gp as gp_module

    base = gp_module.log_marginal_likelihood

    def with_prior(theta, x, z):
        value, grad = base(theta, x, z)
        if not np.isfinite(value):
            return value, grad
        grad = grad.copy()
        if length:
            squared = np.exp(2.0 * theta[1:-1])
            value -= float((0.1 * squared + 0.1 / squared).sum())
            grad[1:-1] -= 0.2 * squared - 0.2 / squared
        if amplitude:
            s2 = np.exp(theta[0])
            value += theta[0] - s2
            grad[0] += 1.0 - s2
        if noise:
            n2 = np.exp(theta[-1])
            value += 0.1 * theta[-1] - 30.0 * n2
            grad[-1] += 0.1 - 30.0 * n2
        return value, grad

    return _Patched((gp_module, "log_marginal_likelihood", with_prior))


def _gp_bounds(length_high: float):
    return (bo, "MAX_LENGTH_SCALE", length_high)


VARIANTS = {
    "default": lambda: contextlib.nullcontext(),
    "log-ei": lambda: _Patched((bo, "_scaled_ei", _scaled_log_ei(False))),
    "known-level": lambda: _Patched((bo, "_scaled_ei", _scaled_log_ei(True))),
    "box-weights-cap-2": lambda: _Patched((bo, "TrustRegion", _region(weight_cap=2.0))),
    "box-weights-cap-1": lambda: _Patched((bo, "TrustRegion", _region(weight_cap=1.0))),
    "gp-length-max-100": lambda: _Patched(_gp_bounds(100.0)),
    "gp-length-max-30": lambda: _Patched(_gp_bounds(30.0)),
    "gp-length-max-10": lambda: _Patched(_gp_bounds(10.0)),
    "gp-length-max-5": lambda: _Patched(_gp_bounds(5.0)),
    "gp-length-max-2": lambda: _Patched(_gp_bounds(2.0)),
    "halve-after-d8": lambda: _Patched((bo, "TrustRegion", _region(failure_dim=8))),
    "halve-after-d16": lambda: _Patched((bo, "TrustRegion", _region(failure_dim=16))),
    "restart-below-2^-4": lambda: _Patched((bo, "TrustRegion", _region(min_length=2.0**-4))),
    "axis-256": lambda: _Patched((bo, "TrustRegion", _axis_moves(256, 1))),
    "axis-1024": lambda: _Patched((bo, "TrustRegion", _axis_moves(1024, 1))),
    "axis-1024-2": lambda: _Patched((bo, "TrustRegion", _axis_moves(1024, 2))),
    "no-stall-moves": lambda: _Patched((bo, "AXIS_MOVES", 0)),
    "stall-20": lambda: _Patched((bo, "STALL_ROLLOUTS", 20)),
    "candidates-4096": lambda: _Patched((bo, "CANDIDATES", 4096)),
    "halve-after-2-batches": lambda: _Patched((bo, "TrustRegion", _region(min_failures=2))),
    "halve-after-3-batches": lambda: _Patched((bo, "TrustRegion", _region(min_failures=3))),
    "optuna-prior": lambda: _with_prior(),
    "optuna-prior-length": lambda: _with_prior(amplitude=False, noise=False),
    "optuna-prior-noise": lambda: _with_prior(length=False, amplitude=False),
    # the believer batch before the first failure too (the top q's place taken by it):
    "fantasy-batch": lambda: _Patched((bo, "top_scored", bo.believer_batch)),
    # the committed search since 770a66d (the name of its measurement before it was adopted):
    "fantasy-after-failure": lambda: contextlib.nullcontext(),
    "top-q-after-failure": lambda: _Patched((bo, "believer_batch", bo.top_scored)),
    "thompson": lambda: _Patched((bo, "choose_batch", _thompson())),
    "thompson-before-failure": lambda: _Patched((bo, "choose_batch", _thompson(after_failure=False))),
    "thompson-512": lambda: _Patched((bo, "choose_batch", _thompson(limit=512))),
    "success-1": lambda: _Patched((trust_region, "SUCCESS_TOLERANCE", 1)),
    "success-2": lambda: _Patched((trust_region, "SUCCESS_TOLERANCE", 2)),
}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seeds", default="100-119", help="a-b")
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--problems", nargs="+", default=list(BUDGETS))
    parser.add_argument(
        "--variants", nargs="+", default=list(VARIANTS), help="names of VARIANTS, or several joined by '+'"
    )
    parser.add_argument("--out", default="variants", help="run name")
    args = parser.parse_args()
    threadpool_limits(limits=1, user_api="blas")  # as find_counterexamples runs the search
    first, last = (int(s) for s in args.seeds.split("-"))
    seeds = list(range(first, last + 1))
    results: dict[str, dict[str, dict]] = {}
    for name in args.problems:
        robustness, dim = tuning_problem(name)
        budget = BUDGETS[name]
        results[name] = {}
        for variant in args.variants:
            with contextlib.ExitStack() as stack:
                for part in variant.split("+"):
                    stack.enter_context(VARIANTS[part]())
                from pytest_policysafety.falsify import SEARCHES

                # CANDIDATES is read here, so a patched value takes effect
                SEARCHES["_variant"] = lambda batch: bo.BayesianSearch(candidates=bo.CANDIDATES, batch=batch)
                runs = [first_failure("_variant", s, budget, args.batch, robustness, dim) for s in seeds]
                del SEARCHES["_variant"]
            counts = [r["rollouts"] or budget + 1 for r in runs]
            overhead = statistics.median(
                1000 * (r["wall_s"] - r["rollout_s"]) / (r["rollouts"] or budget) for r in runs
            )
            results[name][variant] = {"counts": counts, "overhead_ms_per_rollout_median": round(overhead, 2)}
            found = sum(c <= budget for c in counts)
            print(
                name,
                variant,
                f"median {statistics.median(counts):g} ({found}/{len(counts)})",
                counts,
                f"{overhead:.1f} ms",
                flush=True,
            )
    print(f"\nseeds {args.seeds}, batch {args.batch}: median rollouts to the first failure (found), overhead")
    print("| variant | " + " | ".join(f"{p} (budget {BUDGETS[p]})" for p in args.problems) + " |")
    print("|---|" + "---|" * len(args.problems))
    for variant in args.variants:
        cells = []
        for name in args.problems:
            r = results[name][variant]
            counts = r["counts"]
            cells.append(
                f"{statistics.median(counts):g} ({sum(c <= BUDGETS[name] for c in counts)}/{len(counts)}), "
                f"{r['overhead_ms_per_rollout_median']:.1f} ms"
            )
        print(f"| {variant} | " + " | ".join(cells) + " |")
    save_json(
        result_path(__file__.replace("search_variants", "search_settings"), f"{args.out}.json"),
        {
            "date": date.today().isoformat(),
            "machine": machine(),
            "command": f"python benchmarks/search_variants.py --seeds {args.seeds} --batch {args.batch} "
            f"--problems {' '.join(args.problems)} --variants {' '.join(args.variants)} --out {args.out}",
            "budgets": BUDGETS,
            "rollouts_to_first_failure": results,
        },
    )


if __name__ == "__main__":
    main()
