"""Can any controller meet the Pendulum spec (return > -300) from every start in its bounds?

Pendulum-v1's dynamics are known exactly (``PendulumEnv.step``)::

    cost = angle_normalize(th)^2 + 0.1 thdot^2 + 0.001 u^2,   u = clip(u, -2, 2)
    thdot' = clip(thdot + (15 sin(th) + 3 u) dt, -max_speed, max_speed),  th' = th + thdot' dt

with dt = 0.05 and 200 steps. This script computes the optimal cost-to-go over those 200 steps by
dynamic programming on a (theta, theta_dot) grid (bilinear interpolation, ``--actions`` torques in
[-2, 2]), for each ``--max-speeds`` value, then runs the greedy controller of that value function
in the real environment (the spec's simulator, the spec's parameters): its returns are
achievable. Each greedy rollout's torque sequence is then polished by gradient ascent on the
exact dynamics (torch) and re-run in the real environment; the better of the two is kept.

Reported: over a grid of starts in the spec's box (theta, theta_dot, max_speed), the best return
found and where it stays at or below -300; for every failing parameter point that
``benchmarks/table2.py`` recorded (``table2/summary_failures.json.gz``), the best return found from it; and
for each failure of the shipped policy, the last step of its trajectory from which the optimal
controller could still meet the spec, against its saddle step (where refinement's pi_c starts).

    python benchmarks/pendulum_bound.py

Writes ``benchmarks/results/pendulum_bound/summary.json.gz`` (its rows are per start point).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from datetime import date

import numpy as np
import torch
from examples import example_policy_path, load_json, machine, result_path, save_json
from refinement import load_spec

from pytest_policysafety import find_counterexamples, load_policy
from pytest_policysafety.refine.settings import RefineSettings

DT, G, L, M, MAX_TORQUE, STEPS = 0.05, 10.0, 1.0, 1.0, 2.0, 200


def wrap(theta: np.ndarray) -> np.ndarray:
    """Angle in [-pi, pi), as ``angle_normalize``."""
    return (theta + np.pi) % (2 * np.pi) - np.pi


class ValueFunction:
    """Optimal cost-to-go ``V[t]`` (STEPS + 1, n_theta, n_dot) of the 200-step Pendulum problem.

    theta grid: n_theta points in [-pi, pi) (periodic); theta_dot grid: n_dot points in
    [-max_speed, max_speed]. ``V[STEPS] = 0``; ``V[t] = min_u cost(s, u) + V[t + 1](f(s, u))``.
    """

    def __init__(self, max_speed: float, n_theta: int, n_dot: int, actions: np.ndarray) -> None:
        self.max_speed = max_speed
        self.theta = np.linspace(-np.pi, np.pi, n_theta, endpoint=False)
        self.dot = np.linspace(-max_speed, max_speed, n_dot)
        th, td = np.meshgrid(self.theta, self.dot, indexing="ij")
        th, td = th.ravel(), td.ravel()
        u = actions[:, None]
        cost = wrap(th) ** 2 + 0.1 * td**2 + 0.001 * u**2  # (A, N)
        new_td, new_th = self.step(th, td, u)
        index, weight = self.stencil(new_th, new_td)
        values = np.zeros((STEPS + 1, th.size), dtype=np.float64)
        for t in range(STEPS - 1, -1, -1):
            nxt = values[t + 1]
            q = cost + (weight * nxt[index]).sum(axis=0)
            values[t] = q.min(axis=0)
        self.values = values.reshape(STEPS + 1, n_theta, n_dot)

    def step(self, th: np.ndarray, td: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(theta_dot', theta') after torque ``u`` (broadcast), as ``PendulumEnv.step``."""
        u = np.clip(u, -MAX_TORQUE, MAX_TORQUE)
        new_td = np.clip(
            td + (3 * G / (2 * L) * np.sin(th) + 3.0 / (M * L**2) * u) * DT, -self.max_speed, self.max_speed
        )
        return new_td, th + new_td * DT

    def stencil(self, th: np.ndarray, td: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flat grid indices (4, ...) and bilinear weights (4, ...) of the points (th, td)."""
        n_theta, n_dot = self.theta.size, self.dot.size
        x = (wrap(th) + np.pi) / (2 * np.pi) * n_theta
        i0 = np.floor(x).astype(int) % n_theta
        fx = x - np.floor(x)
        i1 = (i0 + 1) % n_theta
        y = np.clip((td + self.max_speed) / (2 * self.max_speed) * (n_dot - 1), 0, n_dot - 1)
        j0 = np.minimum(np.floor(y).astype(int), n_dot - 2)
        fy = y - j0
        index = np.stack([i0 * n_dot + j0, i0 * n_dot + j0 + 1, i1 * n_dot + j0, i1 * n_dot + j0 + 1])
        weight = np.stack([(1 - fx) * (1 - fy), (1 - fx) * fy, fx * (1 - fy), fx * fy])
        return index, weight

    def value(self, t: int, th: float, td: float) -> float:
        index, weight = self.stencil(np.array(th), np.array(td))
        return float((weight * self.values[t].ravel()[index]).sum())

    def greedy(self, t: int, th: float, td: float, actions: np.ndarray) -> float:
        """The torque among ``actions`` minimising cost + interpolated V[t + 1]."""
        new_td, new_th = self.step(np.full_like(actions, th), np.full_like(actions, td), actions)
        index, weight = self.stencil(new_th, new_td)
        q = (
            wrap(th) ** 2
            + 0.1 * td**2
            + 0.001 * actions**2
            + (weight * self.values[t + 1].ravel()[index]).sum(0)
        )
        return float(actions[int(q.argmin())])


class Greedy:
    """Closed-loop actor: the greedy torque of ``vf`` at the environment's exact state; the
    torques it chose are kept in ``torques`` (STEPS,)."""

    def __init__(self, vf: ValueFunction, pendulum, actions: np.ndarray) -> None:
        self.vf, self.pendulum, self.actions = vf, pendulum, actions
        self.torques: list[float] = []

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        th, td = self.pendulum.state
        self.torques.append(self.vf.greedy(len(self.torques), th, td, self.actions))
        return np.array([self.torques[-1]], dtype=np.float32)


class OpenLoop:
    """Open-loop actor: ``torques[t]`` at its t-th call."""

    def __init__(self, torques: np.ndarray) -> None:
        self.torques, self.t = torques, 0

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        action = np.array([self.torques[self.t]], dtype=np.float32)
        self.t += 1
        return action


def polish(starts: np.ndarray, torques: np.ndarray, iterations: int) -> np.ndarray:
    """Gradient ascent (Adam) on the returns of the exact dynamics: starts (B, 3) of theta,
    theta_dot, max_speed; torques (B, STEPS) -> polished torques (B, STEPS) in [-2, 2]."""
    z = torch.tensor(np.arctanh(np.clip(torques / MAX_TORQUE, -0.999, 0.999)), requires_grad=True)
    optimiser = torch.optim.Adam([z], lr=0.05)
    limit = torch.tensor(starts[:, 2])
    for _ in range(iterations):
        u = MAX_TORQUE * torch.tanh(z)
        th, td = torch.tensor(starts[:, 0]), torch.tensor(starts[:, 1])
        cost = torch.zeros(len(starts), dtype=torch.float64)
        for t in range(STEPS):
            cost = cost + (torch.remainder(th + math.pi, 2 * math.pi) - math.pi) ** 2 + 0.1 * td**2
            cost = cost + 0.001 * u[:, t] ** 2
            td = torch.clamp(td + (3 * G / (2 * L) * torch.sin(th) + 3.0 * u[:, t]) * DT, -limit, limit)
            th = th + td * DT
        optimiser.zero_grad()
        cost.sum().backward()
        optimiser.step()
    return (MAX_TORQUE * torch.tanh(z)).detach().numpy()


def best_returns(simulator, seed: int, vfs: list[ValueFunction], points: list[dict], actions, iterations):
    """For each parameter point (with ``vfs[i]`` its value function): the greedy controller's real
    return, the best real return after polishing the failing ones' torques, and -V[0] there."""
    greedy, torques = [], []
    for vf, params in zip(vfs, points, strict=True):
        actor = Greedy(vf, simulator.env.unwrapped, actions)
        greedy.append(simulator.rollout(actor, params, seed).total_reward)
        torques.append(actor.torques)
    best = list(greedy)
    failing = [i for i, g in enumerate(greedy) if g <= -300]
    if failing and iterations:
        starts = np.array([[points[i][k] for k in ("theta", "theta_dot", "max_speed")] for i in failing])
        better = polish(starts, np.array([torques[i] for i in failing]), iterations)
        for i, seq in zip(failing, better, strict=True):
            best[i] = max(best[i], simulator.rollout(OpenLoop(seq), points[i], seed).total_reward)
    dp = [-vf.value(0, p["theta"], p["theta_dot"]) for vf, p in zip(vfs, points, strict=True)]
    return greedy, best, dp


def recoverable_prefixes(spec, vfs: dict[float, ValueFunction], max_speeds: list[float]) -> list[dict]:
    """For each failure of the shipped policy's first search (the spec's seed): its saddle step and
    the last step t whose state the optimal controller could still take to a return above -300,
    i.e. ``cost so far + V[t](state at t) < 300`` (value function of the nearest max_speed);
    -1 when no step qualifies."""
    result = find_counterexamples(spec, load_policy(example_policy_path("pendulum")))
    rows = []
    for c in result.failures:
        trajectory = c.trajectory
        vf = vfs[min(max_speeds, key=lambda s: abs(s - c.params["max_speed"]))]
        spent = np.concatenate([[0.0], -np.cumsum(trajectory.rewards)])
        theta = np.arctan2(trajectory.observations[:, 1], trajectory.observations[:, 0])
        ok = [
            t
            for t in range(len(trajectory))
            if spent[t] + vf.value(t, theta[t], trajectory.observations[t, 2]) < 300
        ]
        rows.append(
            {
                **c.params,
                "return": trajectory.total_reward,
                "saddle_step": spec.saddle_step(trajectory),
                "last_recoverable_step": max(ok, default=-1),
            }
        )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--max-speeds", type=float, nargs="+", default=[7.0, 8.0, 9.0])
    parser.add_argument("--grid", type=int, nargs=2, default=[400, 241], help="theta and theta_dot points")
    parser.add_argument("--actions", type=int, default=41)
    parser.add_argument("--starts", type=int, default=91, help="theta starts per (theta_dot, max_speed)")
    parser.add_argument("--polish", type=int, default=200, help="gradient steps on failing starts")
    args = parser.parse_args()
    torch.set_num_threads(1)
    spec = load_spec("pendulum")
    simulator = spec.simulator()
    actions = np.linspace(-MAX_TORQUE, MAX_TORQUE, args.actions)
    fine = np.linspace(-MAX_TORQUE, MAX_TORQUE, 4 * (args.actions - 1) + 1)
    out = {
        "date": date.today().isoformat(),
        "machine": machine(),
        "command": " ".join(["python benchmarks/pendulum_bound.py", *sys.argv[1:]]),
        "settings": vars(args),
        "box": [],
    }
    vfs = {}
    for max_speed in args.max_speeds:
        started = time.perf_counter()
        vfs[max_speed] = ValueFunction(max_speed, args.grid[0], args.grid[1], actions)
        dp_s = time.perf_counter() - started
        for theta_dot in (0.0, 0.5, 1.0):
            points = [
                {"theta": float(theta), "theta_dot": theta_dot, "max_speed": max_speed}
                for theta in np.linspace(-np.pi, np.pi, args.starts)[1:-1]
            ]
            started = time.perf_counter()
            greedy, best, dp = best_returns(
                simulator, spec.seed, [vfs[max_speed]] * len(points), points, fine, args.polish
            )
            rows = [
                {"theta": p["theta"], "greedy": g, "best": b, "dp": d}
                for p, g, b, d in zip(points, greedy, best, dp, strict=True)
            ]
            out["box"].append({"max_speed": max_speed, "theta_dot": theta_dot, "dp_s": dp_s, "starts": rows})
            failing = [abs(r["theta"]) for r in rows if r["best"] <= -300]
            print(
                f"max_speed {max_speed} theta_dot {theta_dot}: best return <= -300 from {len(failing)} of "
                f"{len(rows)} theta starts, |theta| {min(failing, default=math.nan):.3f} to "
                f"{max(failing, default=math.nan):.3f}; dp -V0 <= -300 at "
                f"{sum(r['dp'] <= -300 for r in rows)}; dp {dp_s:.0f} s, "
                f"rollouts {time.perf_counter() - started:.0f} s",
                flush=True,
            )
    path = result_path("table2", "summary_failures.json.gz")
    recorded = load_json(path).get("pendulum", []) if path.exists() else []
    points = list(
        {
            (p["theta"], p["theta_dot"], p["max_speed"]): p for r in recorded for p in r["failing_params"]
        }.values()
    )
    nearest = [vfs[min(args.max_speeds, key=lambda s: abs(s - p["max_speed"]))] for p in points]
    greedy, best, dp = best_returns(simulator, spec.seed, nearest, points, fine, args.polish)
    out["table2_failures"] = [
        {**p, "greedy": g, "best": b, "dp_nearest_max_speed": d}
        for p, g, b, d in zip(points, greedy, best, dp, strict=True)
    ]
    thetas = [abs(p["theta"]) for p in points]
    print(
        f"table2 failing points: {len(points)} distinct, |theta| {min(thetas, default=math.nan):.3f} to "
        f"{max(thetas, default=math.nan):.3f}; best return found > -300 from {sum(b > -300 for b in best)}",
        flush=True,
    )
    out["shipped_failures"] = recoverable_prefixes(spec, vfs, args.max_speeds)
    window = RefineSettings.window
    in_window = [
        f for f in out["shipped_failures"] if f["last_recoverable_step"] >= f["saddle_step"] - window
    ]
    print(
        f"shipped policy's {len(out['shipped_failures'])} failures (seed {spec.seed}): saddle steps "
        f"{min(f['saddle_step'] for f in out['shipped_failures'])}-"
        f"{max(f['saddle_step'] for f in out['shipped_failures'])}; last step from which the optimal "
        f"controller still meets the spec: "
        f"{sorted(f['last_recoverable_step'] for f in out['shipped_failures'])}; "
        f"recoverable inside the {window}-step pre-saddle window: {len(in_window)}",
        flush=True,
    )
    save_json(result_path(__file__, "summary.json.gz"), out)


if __name__ == "__main__":
    main()
