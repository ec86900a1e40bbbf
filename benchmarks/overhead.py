"""Search overhead per BO iteration against the number of points n and the dimension d.

One GP on synthetic data: the Styblinski-Tang function (smooth, 2^d local minima) on ``[0, 1]^d``
at uniform random points. For each (d, n), a window of ``--refit-every`` iterations ending at n,
as the BO loop runs them: iteration i fits the GP to the first ``n - w + i + 1`` points (the
hyperparameters refitted at the window's first iteration, fixed at the others) and maximises EI
over 1024 fresh Sobol candidates. Beforehand, untimed, the GP is fitted with hyperparameter
optimisation on the first ``n - w`` points: the replaced implementation's timed refit starts
warm from it (ours starts from its defaults).

Two implementations, interleaved in one run on the same data:

- ``ours``: ``pytest_policysafety.search``'s GP (own marginal likelihood with analytic gradients,
  Cholesky extended by the new rows between refits) with the EI maximiser the search used before
  its trust region (one finite-difference L-BFGS-B polish of EI after the candidates; kept here as
  ``polish_maximise``). The search now scores 1024 candidates and polishes nothing, so its
  maximisation costs at most this table's.
- ``sklearn``: the implementation it replaced, kept here only for comparison: scikit-learn's
  ``GaussianProcessRegressor`` refit (L-BFGS-B capped at 25 iterations, warm-started), a full
  Cholesky per fit, and three rounds of 128 local random points after the candidates.

    python benchmarks/overhead.py

Writes ``benchmarks/results/overhead/<--out>.json`` (default ``polish-maximiser``) and prints a
Markdown table: per (d, n), the median
over ``--repeats`` of the amortised milliseconds per GP per iteration (window total / w), of the
slowest iteration, and of the parts (one refit, one fixed-hyperparameter fit, one maximisation).
Each time is wall clock and, in brackets, this process's CPU time: on a shared machine the wall
clock also counts the time other processes held the core.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
import warnings
from collections.abc import Callable
from datetime import date
from pathlib import Path

import numpy as np
from examples import machine, result_path, save_json
from scipy.linalg import cho_solve, cholesky, solve_triangular
from scipy.optimize import minimize
from sklearn.exceptions import ConvergenceWarning
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import ConstantKernel, Matern, WhiteKernel
from threadpoolctl import threadpool_info, threadpool_limits

from pytest_policysafety.search.acquisition import expected_improvement
from pytest_policysafety.search.bo import sobol_points
from pytest_policysafety.search.gp import PredicateGP, matern52

ROOT = Path(__file__).resolve().parent.parent


def styblinski_tang(u: np.ndarray) -> np.ndarray:
    """Styblinski-Tang on the unit cube, ``u`` (m, d) -> (m,)."""
    x = 10.0 * u - 5.0
    return 0.5 * (x**4 - 16.0 * x**2 + 5.0 * x).sum(1)


class SklearnGP:
    """The replaced PredicateGP: scikit-learn refits, numpy posterior, full Cholesky per fit."""

    def __init__(self, dim: int, seed: int) -> None:
        self.seed = seed
        self.kernel = ConstantKernel(1.0, (1e-2, 1e2)) * Matern(
            length_scale=np.full(dim, 0.3), length_scale_bounds=(1e-2, 1e2), nu=2.5
        ) + WhiteKernel(1e-4, (1e-8, 1e-1))

    @staticmethod
    def _optimiser(objective, theta, bounds):
        result = minimize(
            objective, theta, method="L-BFGS-B", jac=True, bounds=bounds, options={"maxiter": 25}
        )
        return result.x, float(result.fun)

    def fit(self, x: np.ndarray, y: np.ndarray, *, optimise: bool) -> None:
        self._mean, sd = float(np.mean(y)), float(np.std(y))
        self._sd = sd if sd > 1e-12 else 1.0
        z = (y - self._mean) / self._sd
        if optimise:
            model = GaussianProcessRegressor(self.kernel, optimizer=self._optimiser, random_state=self.seed)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", ConvergenceWarning)
                self.kernel = model.fit(x, z).kernel_
        self._amplitude = float(self.kernel.k1.k1.constant_value)
        self._length_scales = np.asarray(self.kernel.k1.k2.length_scale, dtype=float)
        k = self._amplitude * matern52(x, x, self._length_scales)
        k[np.diag_indices_from(k)] += float(self.kernel.k2.noise_level) + 1e-10
        self._chol = cholesky(k, lower=True)
        self._alpha = cho_solve((self._chol, True), z)
        self._x = x

    @property
    def y_scale(self) -> float:
        return self._sd

    def predict(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        k_star = self._amplitude * matern52(u, self._x, self._length_scales)
        v = solve_triangular(self._chol, k_star.T, lower=True)
        var = np.maximum(self._amplitude - (v * v).sum(0), 1e-18)
        return self._mean + self._sd * (k_star @ self._alpha), self._sd * np.sqrt(var)


def local_rounds_maximise(acquisition, candidates, allowed, rng):
    """The replaced maximiser: candidates, then 128 local random points at radii 0.05, 0.015, 0.005."""
    scores = np.where(allowed(candidates), acquisition(candidates), -np.inf)
    i = int(np.argmax(scores))
    best, best_score = candidates[i], scores[i]
    if best_score <= 0:
        return best
    for radius in (0.05, 0.015, 0.005):
        local = np.clip(best + rng.uniform(-radius, radius, size=(128, candidates.shape[1])), 0.0, 1.0)
        local_scores = np.where(allowed(local), acquisition(local), -np.inf)
        j = int(np.argmax(local_scores))
        if local_scores[j] > best_score:
            best, best_score = local[j], local_scores[j]
    return best


_STEP = 1e-6  # forward-difference step in the unit cube
POLISH_FTOL = 1e-6


def polish_maximise(
    acquisition: Callable[[np.ndarray], np.ndarray],
    candidates: np.ndarray,
    allowed: Callable[[np.ndarray], np.ndarray],
    rng: np.random.Generator | None = None,
    *,
    polish_iterations: int = 40,
) -> np.ndarray | None:
    """The best allowed point found of ``acquisition`` (m, dim) -> (m,) over ``[0, 1]^dim``.

    Scores the ``candidates`` (m, dim), then polishes the best allowed one with one L-BFGS-B run
    in the cube (at most ``polish_iterations`` iterations) on forward-difference gradients: each
    gradient is one vectorised call on ``dim + 1`` points. The polished point is returned when it
    is allowed and scores higher; otherwise the best candidate. Returns (dim,), or None when no
    candidate is allowed. Deterministic: ``rng`` is accepted for callers and not used.

    The search's maximiser until the trust region replaced it (``search/bo.py`` now scores the
    region's candidates and takes the best ``q``, with no polish); kept here so that the table
    this script printed can be reproduced.
    """
    scores = np.where(allowed(candidates), acquisition(candidates), -np.inf)
    i = int(np.argmax(scores))
    if not np.isfinite(scores[i]):
        return None
    best, best_score = candidates[i], float(scores[i])
    if best_score <= 1e-200 or polish_iterations < 1:  # nothing to gain, or its scale would overflow
        return best
    polished, polished_score = _polish(acquisition, best, best_score, polish_iterations)
    if polished_score > best_score and allowed(polished[None, :])[0]:
        return polished
    return best


def _polish(
    acquisition: Callable[[np.ndarray], np.ndarray], start: np.ndarray, score: float, iterations: int
) -> tuple[np.ndarray, float]:
    """L-BFGS-B ascent of ``acquisition`` from ``start`` (dim,) whose value is ``score`` > 0."""
    dim = len(start)

    def objective(u: np.ndarray) -> tuple[float, np.ndarray]:
        step = np.where(u + _STEP <= 1.0, _STEP, -_STEP)  # stay inside the cube
        values = acquisition(np.vstack([u, u + np.diag(step)])) / -score  # about -1: well scaled
        return float(values[0]), (values[1:] - values[0]) / step

    result = minimize(
        objective,
        start,
        method="L-BFGS-B",
        jac=True,
        bounds=[(0.0, 1.0)] * dim,
        options={"maxiter": iterations, "ftol": POLISH_FTOL},
    )
    return np.clip(result.x, 0.0, 1.0), -float(result.fun) * score


IMPLEMENTATIONS = {"ours": (PredicateGP, polish_maximise), "sklearn": (SklearnGP, local_rounds_maximise)}


def window(name: str, x: np.ndarray, y: np.ndarray, n: int, w: int, seed: int) -> dict:
    """Time ``w`` BO iterations ending at ``n`` points; the first refits the hyperparameters."""
    model, maximiser = IMPLEMENTATIONS[name]
    dim = x.shape[1]
    gp = model(dim, seed)
    gp.fit(x[: n - w], y[: n - w], optimise=True)
    rng = np.random.default_rng([seed, n, dim])
    everywhere = lambda u: np.ones(len(u), dtype=bool)  # noqa: E731
    wall, cpu, fits, maximisations = [], [], [], []
    for i in range(w):
        m = n - w + i + 1
        started, started_cpu = time.perf_counter(), time.process_time()
        gp.fit(x[:m], y[:m], optimise=i == 0)
        fitted = time.process_time()
        best = float(y[:m].min())
        acquisition = lambda u, best=best: expected_improvement(*gp.predict(u), best) / gp.y_scale  # noqa: E731
        maximiser(acquisition, sobol_points(dim, 1024, rng), everywhere, rng)
        wall.append(time.perf_counter() - started)
        cpu.append(time.process_time() - started_cpu)
        fits.append(fitted - started_cpu)
        maximisations.append(cpu[-1] - fits[-1])
    return {
        "amortised_ms": 1e3 * sum(wall) / w,
        "max_ms": 1e3 * max(wall),
        "cpu_amortised_ms": 1e3 * sum(cpu) / w,
        "cpu_max_ms": 1e3 * max(cpu),
        "cpu_refit_ms": 1e3 * fits[0],
        "cpu_fixed_fit_ms": 1e3 * statistics.median(fits[1:]),
        "cpu_maximise_ms": 1e3 * statistics.median(maximisations),
    }


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--sizes", type=int, nargs="+", default=[50, 100, 200, 500, 1000])
    parser.add_argument("--dims", type=int, nargs="+", default=[2, 4, 8])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--refit-every", type=int, default=10)
    parser.add_argument(
        "--out", default="polish-maximiser", help="run name: benchmarks/results/overhead/<out>.json"
    )
    args = parser.parse_args()
    threadpool_limits(limits=1, user_api="blas")  # as find_counterexamples runs the search
    load_before = os.getloadavg()[0]
    rows = []
    for dim in args.dims:
        for n in args.sizes:
            runs: dict[str, list[dict]] = {name: [] for name in IMPLEMENTATIONS}
            for repeat in range(args.repeats):
                data_rng = np.random.default_rng([repeat, dim])
                x = data_rng.random((n, dim))
                y = styblinski_tang(x)
                for name in IMPLEMENTATIONS:  # interleaved: both see the same machine load
                    runs[name].append(window(name, x, y, n, args.refit_every, repeat))
            for name, rs in runs.items():
                row = {"implementation": name, "dim": dim, "n": n}
                row.update({key: statistics.median(r[key] for r in rs) for key in rs[0]})
                rows.append(row)
                print(json.dumps(row), flush=True)
    command = "python benchmarks/overhead.py"
    if args.sizes != parser.get_default("sizes") or args.dims != parser.get_default("dims"):
        command += f" --sizes {' '.join(map(str, args.sizes))} --dims {' '.join(map(str, args.dims))}"
    out = {
        "date": date.today().isoformat(),
        "machine": machine(),
        "command": command + f" --repeats {args.repeats} --refit-every {args.refit_every}",
        "blas_threads": sorted({i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"}),
        "load_average": [load_before, os.getloadavg()[0]],  # 1-minute, at the start and the end
        "rows": rows,
    }
    save_json(result_path(__file__, f"{args.out}.json"), out)
    print()
    print(
        "| d | n | ours: ms/iteration | ours: slowest | sklearn: ms/iteration | sklearn: slowest "
        "| ratio | ours (CPU): refit / fixed fit / maximise ms |"
    )
    print("|---|---|---|---|---|---|---|---|")
    by_key = {(r["implementation"], r["dim"], r["n"]): r for r in rows}
    both = lambda r, key, f: f"{r[key]:{f}} ({r['cpu_' + key]:{f}})"  # noqa: E731
    for dim in args.dims:
        for n in args.sizes:
            ours, old = by_key["ours", dim, n], by_key["sklearn", dim, n]
            cells = [
                dim,
                n,
                both(ours, "amortised_ms", ".1f"),
                both(ours, "max_ms", ".0f"),
                both(old, "amortised_ms", ".1f"),
                both(old, "max_ms", ".0f"),
                f"{old['amortised_ms'] / ours['amortised_ms']:.1f} "
                f"({old['cpu_amortised_ms'] / ours['cpu_amortised_ms']:.1f})",
                " / ".join(
                    f"{ours['cpu_' + part]:.1f}" for part in ("refit_ms", "fixed_fit_ms", "maximise_ms")
                ),
            ]
            print("| " + " | ".join(map(str, cells)) + " |")


if __name__ == "__main__":
    main()
