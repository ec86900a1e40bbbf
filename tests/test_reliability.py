"""Bad input and faults: each gets a clear error naming the spec (or file) and the problem.

A spec that cannot be judged (malformed, raising, returning no number, not fitting the policy) is an
ERROR; an environment that raises or returns NaN under some parameters is a finding (FAILED), kept
with everything the search found before it.
"""

import json
import os
import shutil
import stat
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from pytest_policysafety import EnvironmentFault, find_counterexamples, replay, safety_spec

MALFORMED = """
import math
import numpy as np
from pytest_policysafety import safety_spec

OK = {"masspole": (0.05, 0.15)}

@safety_spec(env="CartPole-v1", bounds={"masspole": (0.2, 0.1)})
def test_low_above_high(trajectory):
    return 1.0

@safety_spec(env="CartPole-v1", bounds={"masspole": (0.1, 0.1)})
def test_low_equals_high(trajectory):
    return 1.0

@safety_spec(env="CartPole-v1", bounds={"masspole": (0.05, math.nan)})
def test_nan_bound(trajectory):
    return 1.0

@safety_spec(env="CartPole-v1", bounds={"masspole": (-math.inf, 0.15)})
def test_infinite_bound(trajectory):
    return 1.0

@safety_spec(env="CartPole-v1", bounds={})
def test_empty_bounds(trajectory):
    return 1.0

@safety_spec(env="CartPole-v1", bounds={"state": [(-0.05, 0.05)] * 3})
def test_short_state(trajectory):
    return 1.0

@safety_spec(env="CartPole-v1", bounds={"pole_mass": (0.05, 0.15)})
def test_unknown_name(trajectory):
    return 1.0

@safety_spec(env="CartPole-v1", bounds=OK, budget=0)
def test_zero_budget(trajectory):
    return 1.0

@safety_spec(env="CartPole-v1", bounds=OK, budget=-3)
def test_negative_budget(trajectory):
    return 1.0

@safety_spec(env="CartPole-v1", bounds=OK, seed=-1)
def test_negative_seed(trajectory):
    return 1.0

@safety_spec(env=42, bounds=OK)
def test_env_is_a_number(trajectory):
    return 1.0

@safety_spec(env="CartPole-v1", bounds=OK)
def test_no_trajectory(observations):
    return 1.0

@safety_spec(env="CartPole-v1", bounds={"masspole": (-0.1, 0.15)})
def test_negative_mass(trajectory):
    return 1.0

@safety_spec(env="CartPole-v1", bounds=OK, nominal={"masspole": "heavy"})
def test_nominal_not_a_number(trajectory):
    return 1.0

@safety_spec(env="CartPole-v1", bounds=OK, env_kwargs=3)
def test_env_kwargs_not_a_mapping(trajectory):
    return 1.0

@safety_spec(env="CartPole-v1", bounds=OK, setup="wind")
def test_setup_not_callable(trajectory):
    return 1.0

@safety_spec(env="CartPole-v1", bounds=OK, distinct_radius=2.0)
def test_radius_too_large(trajectory):
    return 1.0

@safety_spec(env="CartPole-v1", bounds=OK, nominal={"masspole": math.nan})
def test_nan_nominal(trajectory):
    return 1.0

@safety_spec(env="CartPol-v1", bounds=OK, budget=3)
def test_env_id_typo(trajectory):
    return 1.0

@safety_spec(env="CartPole-v1", bounds=OK, budget=4)
def test_good(trajectory):
    return 2.4 - np.abs(trajectory.signal("x")).max()
"""

MALFORMED_MESSAGES = [
    "*SpecError: safety spec 'test_low_above_high': bounds for 'masspole' need low < high, got (0.2, 0.1)",
    "*SpecError: safety spec 'test_low_equals_high': bounds for 'masspole' need low < high, got (0.1, 0.1): "
    "a value held fixed is not searched; set it in setup= instead (it runs after reset and the adapter)",
    "*SpecError: safety spec 'test_nan_bound': bounds for 'masspole' must be finite, got (0.05, nan)",
    "*SpecError: safety spec 'test_infinite_bound': bounds for 'masspole' must be finite, got (-inf, 0.15)",
    "*SpecError: safety spec 'test_empty_bounds': bounds must be a non-empty mapping of name -> (low, high)",
    "*SpecError: safety spec 'test_short_state': parameter 'state' takes a list of 4 (low, high) pairs",
    "*SpecError: safety spec 'test_unknown_name': unknown parameter 'pole_mass' for this environment; valid names are [[]'force_mag', 'gravity', 'length', 'masscart', 'masspole', 'state'[]]*",
    "*SpecError: safety spec 'test_zero_budget': budget must be a positive integer, got 0",
    "*SpecError: safety spec 'test_negative_budget': budget must be a positive integer, got -3",
    "*SpecError: safety spec 'test_negative_seed': seed must be a non-negative integer, got -1",
    "*SpecError: safety spec 'test_env_is_a_number': env must be a gymnasium id or a callable returning an Env, got 42",
    "*SpecError: safety spec 'test_no_trajectory': the spec function must take a 'trajectory' argument",
    "*SpecError: safety spec 'test_negative_mass': bounds of 'masspole' (-0.1, 0.15) leave its valid range (0.0, inf)",
    "*SpecError: safety spec 'test_nominal_not_a_number': nominal[[]'masspole'[]] must be a number, got 'heavy'",
    "*SpecError: safety spec 'test_env_kwargs_not_a_mapping': env_kwargs must be a mapping, got 3",
    "*SpecError: safety spec 'test_setup_not_callable': setup must be a callable setup(env, params), got 'wind'",
    "*SpecError: safety spec 'test_radius_too_large': distinct_radius must be in (0, 1], got 2.0",
    "*SpecError: safety spec 'test_nan_nominal': nominal values must be finite, got masspole=nan",
]


def test_malformed_specs_are_errors_naming_the_spec_and_the_module_s_other_specs_still_run(
    pytester, cartpole_policy_path
):
    pytester.makepyfile(test_specs=MALFORMED)
    result = pytester.runpytest(f"--policy={cartpole_policy_path}")
    result.assert_outcomes(passed=1, errors=len(MALFORMED_MESSAGES) + 1)
    result.stdout.fnmatch_lines(
        [
            *MALFORMED_MESSAGES,
            "*SpecError: safety spec 'test_env_id_typo': cannot make environment 'CartPol-v1': *",
        ]
    )
    result.stdout.fnmatch_lines(["*ERROR at call of test_low_above_high*"])
    assert "Traceback" not in result.stdout.str() and "falsify.py" not in result.stdout.str()


def test_malformed_specs_error_even_without_a_policy(pytester):
    pytester.makepyfile(test_specs=MALFORMED)
    # the typo'd id needs a run to show, and a policy: without one, specs that need it stop the session
    result = pytester.runpytest("-k", "not good and not typo")
    result.assert_outcomes(errors=len(MALFORMED_MESSAGES))
    assert pytester.runpytest().ret == pytest.ExitCode.USAGE_ERROR


RETURNS = """
import numpy as np
from pytest_policysafety import always, safety_spec, signal

OK = {"masspole": (0.05, 0.15)}

@safety_spec(env="CartPole-v1", bounds=OK, budget=3)
def test_returns_none(trajectory):
    trajectory.total_reward > 100

@safety_spec(env="CartPole-v1", bounds=OK, budget=3)
def test_returns_nan(trajectory):
    return float("nan")

@safety_spec(env="CartPole-v1", bounds=OK, budget=3)
def test_returns_a_string(trajectory):
    return "safe"

@safety_spec(env="CartPole-v1", bounds=OK, budget=3)
def test_returns_a_non_numeric_mapping(trajectory):
    return {"angle": 0.1, "position": [1.0, 2.0]}

calls = []

@safety_spec(env="CartPole-v1", bounds=OK, budget=3)
def test_changes_its_predicates(trajectory):
    calls.append(1)
    return {"angle": 1.0} if len(calls) == 1 else {"angle": 1.0, "position": 1.0}

@safety_spec(env="CartPole-v1", bounds=OK, budget=3)
def test_window_after_the_end(trajectory):
    return always(signal("x") < 2.4, (1000, 1100))

@safety_spec(env=lambda: 42, bounds={"wind": (0.0, 1.0)}, setup=lambda env, params: None, budget=3)
def test_env_callable_returns_no_env(trajectory):
    return 1.0

@safety_spec(env="CartPole-v1", bounds=OK, budget=3)
def test_raises(trajectory):
    steps = len(trajectory)
    return 1.0 / (steps - steps)
"""


def test_bad_return_values_and_raising_specs_are_errors_of_the_spec_not_counterexamples(
    pytester, cartpole_policy_path, tmp_path
):
    pytester.makepyfile(test_specs=RETURNS)
    report = tmp_path / "report.json"
    result = pytester.runpytest(f"--policy={cartpole_policy_path}", f"--safety-report={report}")
    result.assert_outcomes(errors=8)
    result.stdout.fnmatch_lines(
        [
            "*SpecError: safety spec 'test_returns_none': the spec returned None (NoneType); return a float robustness*",
            "*SpecError: safety spec 'test_returns_nan': the spec returned nan; robustness must be finite",
            "*SpecError: safety spec 'test_returns_a_string': the spec returned 'safe' (str)*",
            "*SpecError: safety spec 'test_returns_a_non_numeric_mapping': predicate 'position' returned [[]1.0, 2.0[]] (list)*",
            "*SpecError: safety spec 'test_changes_its_predicates': returned predicates [[]'angle', 'position'[]], but earlier calls returned [[]'angle'[]]",
            "*SpecError: safety spec 'test_window_after_the_end': the spec returned inf; robustness must be finite: "
            "the window (1000, 1100) of always(x < 2.4, (1000, 1100)) starts at step 1000, after the last step *",
            "*SpecError: safety spec 'test_env_callable_returns_no_env': env callable returned int, not a gymnasium.Env",
            # the raising spec: its own traceback, from its own code, and which rollout raised
            "*ERROR at call of test_raises*",
            ">       return 1.0 / (steps - steps)",
            "E       ZeroDivisionError: float division by zero",
            "E       raised by safety spec 'test_raises' scoring the rollout with params {'masspole': *} (seed 0)",
            "test_specs.py:*: ZeroDivisionError",
        ]
    )
    out = result.stdout.str()
    assert "SafetySpecFailure" not in out and "Most severe counterexample" not in out
    assert json.loads(report.read_text())["specs"] == []  # nothing was judged, nothing is reported


@pytest.mark.parametrize(
    "name, content, problem",
    [
        ("missing.zip", None, "no such policy file"),
        ("truncated.zip", "truncated", "truncated or corrupt zip archive*"),
        (
            "policy.onnx",
            b"\x08\x07onnx",
            "unknown policy format: expected a Stable-Baselines3 .zip, a torch.save state_dict, "
            "a .safetensors file or (with --policy-trust) a TorchScript .pt",
        ),
        ("empty.zip", b"", "the file is empty"),
    ],
)
def test_policy_file_problems_are_errors_naming_the_file(
    pytester, cartpole_policy_path, tmp_path, name, content, problem
):
    path = tmp_path / name
    if content == "truncated":
        path.write_bytes(cartpole_policy_path.read_bytes()[:5000])
    elif content is not None:
        path.write_bytes(content)
    pytester.makepyfile(test_specs=MALFORMED)
    result = pytester.runpytest(f"--policy={path}", "-k", "good")
    result.assert_outcomes(errors=1)
    result.stdout.fnmatch_lines(["*ERROR at setup of test_good*", f"E   *PolicyError: {path}: {problem}"])


@pytest.mark.parametrize(
    "option, path, problem",
    [
        ("--policy", "/dev/zero", "a character device, not a policy file"),
        ("--policy", "/proc/self/mem", "cannot read the policy file: Input/output error"),
        ("--policy-normalization", "/proc/self/mem", "cannot read the observation normalisation file: *"),
    ],
)
def test_a_policy_file_that_is_a_device_or_cannot_be_read_is_an_error_naming_it(
    pytester, cartpole_policy_path, option, path, problem
):
    # /dev/zero would be read for ever; reading /proc/self/mem at 0 fails with EIO: before, an
    # OSError's traceback through the loader
    if not os.path.exists(path):
        pytest.skip(f"{path} does not exist here")
    policy = path if option == "--policy" else cartpole_policy_path
    pytester.makepyfile(test_specs=MALFORMED)
    extra = [] if option == "--policy" else [f"{option}={path}"]
    result = pytester.runpytest(f"--policy={policy}", *extra, "-k", "good")
    result.assert_outcomes(errors=1)
    result.stdout.fnmatch_lines(["*ERROR at setup of test_good*", f"E   *PolicyError: {path}: {problem}"])
    out = result.stdout.str()
    assert "policies.py" not in out and "normalization.py" not in out and "OSError" not in out


SPACES = """
import gymnasium as gym
from pytest_policysafety import safety_spec

class ThreeActions(gym.Wrapper):
    def __init__(self):
        super().__init__(gym.make("CartPole-v1"))
        self.action_space = gym.spaces.Discrete(3)

@safety_spec(env="Pendulum-v1", bounds={"m": (0.8, 1.2)}, budget=3)
def test_pendulum(trajectory):
    return 1.0

@safety_spec(env=ThreeActions, bounds={"masspole": (0.05, 0.15)}, budget=3)
def test_three_actions(trajectory):
    return 1.0
"""


def test_a_policy_for_other_spaces_is_an_error_naming_the_spec_and_both_spaces(
    pytester, cartpole_policy_path
):
    pytester.makepyfile(test_specs=SPACES)
    result = pytester.runpytest(f"--policy={cartpole_policy_path}")
    result.assert_outcomes(errors=2)
    result.stdout.fnmatch_lines(
        [
            "E   *SpecError: safety spec 'test_pendulum': *cartpole.zip: the policy takes observations of size 4, the environment's observation space is Box(*(3,)*",
            "E   *SpecError: safety spec 'test_three_actions': *cartpole.zip: the policy outputs 2 values, the environment's action space Discrete(3) needs 3",
        ]
    )


class Glitchy(gym.Wrapper):
    """CartPole that breaks at step ``at`` when the parameter ``glitch`` exceeds ``threshold``:
    ``mode`` "raise" raises, "nan" ("inf") returns NaN (inf) observations, "nan-reward"
    ("inf-reward") a NaN (inf) reward,
    "nan-then-raise" returns NaN at ``at`` and raises 3 steps later; "reset" raises in a reset
    with seed 7 (``glitch`` is only set after reset). Below ``upper`` only, when given: a band
    inside the box, away from its corners (where a search may start)."""

    def __init__(self, mode, threshold=0.8, at=12, upper=float("inf")):
        super().__init__(gym.make("CartPole-v1"))
        self.mode, self.threshold, self.at, self.upper = mode, threshold, at, upper
        self.glitch, self.steps = 0.0, 0

    def reset(self, **kwargs):
        self.steps = 0
        if self.mode == "reset" and kwargs.get("seed") == 7:
            raise ValueError("no valid initial state")
        return self.env.reset(**kwargs)

    def step(self, action):
        self.steps += 1
        obs, reward, terminated, truncated, info = self.env.step(action)
        if self.threshold < self.glitch < self.upper:
            if self.steps == self.at and self.mode == "raise":
                raise RuntimeError("simulator diverged")
            if self.steps == self.at and self.mode == "nan-reward":
                reward = float("nan")
            if self.steps == self.at and self.mode == "inf-reward":
                reward = float("inf")
            if self.steps >= self.at and self.mode == "inf":
                obs = np.full_like(obs, np.inf)
            if self.steps >= self.at and self.mode in ("nan", "nan-then-raise"):
                obs = np.full_like(obs, np.nan)
            if self.steps == self.at + 3 and self.mode == "nan-then-raise":
                raise RuntimeError("simulator diverged")
        return obs, reward, terminated, truncated, info


def set_glitch(env, params):
    env.glitch = params["glitch"]


HEAVY = {"masspole": (0.05, 0.25), "length": (0.4, 0.75), "glitch": (0.0, 1.0)}


def glitchy_spec(mode, threshold=0.8, budget=30):
    @safety_spec(env=lambda: Glitchy(mode, threshold), bounds=HEAVY, setup=set_glitch, budget=budget)
    def test_upright(trajectory):
        return {"angle": 0.2 - np.abs(trajectory.signal("theta")).max()}

    return test_upright.safety_spec


@pytest.mark.parametrize("search", ["bo", "random", "hypothesis"])
def test_an_environment_fault_stops_the_search_and_keeps_every_rollout_before_it(cartpole_policy, search):
    faulty = find_counterexamples(glitchy_spec("raise", 0.9), cartpole_policy, search=search, seed=3)
    clean = find_counterexamples(glitchy_spec("raise", 2.0), cartpole_policy, search=search, seed=3)
    fault = faulty.fault
    assert isinstance(fault, EnvironmentFault) and not faulty.passed
    assert fault.step == 12 and fault.problem == "env.step raised RuntimeError: simulator diverged"
    assert fault.params["glitch"] > 0.9 and fault.seed == 3
    assert isinstance(fault.__cause__, RuntimeError)
    # the faulting run is the fault-free run up to the fault, bit for bit, failures included
    before = fault.evaluation - 1
    assert len(faulty.evaluations) == before and 0 < before < len(clean.evaluations)
    assert clean.evaluations[before].params == fault.params
    assert [(e.params, e.robustness) for e in faulty.evaluations] == [
        (e.params, e.robustness) for e in clean.evaluations[:before]
    ]
    assert [c.params for c in faulty.failures] == [c.params for c in clean.failures if c.evaluation <= before]
    assert all(e.params["glitch"] <= 0.9 for e in faulty.evaluations)
    assert faulty.shrunk is None and faulty.to_json()["environment_fault"] == {
        "params": fault.params,
        "seed": 3,
        "step": 12,
        "problem": fault.problem,
        "evaluation": fault.evaluation,
        "phase": "search",
    }
    with pytest.raises(EnvironmentFault) as replayed:  # the finding reproduces
        replay(glitchy_spec("raise", 0.9), cartpole_policy, fault.params, seed=3)
    assert replayed.value.step == 12 and replayed.value.params == fault.params


@pytest.mark.parametrize(
    "mode, step, problem",
    [
        ("nan", 12, "observation 12 contains NaN: [nan, nan, nan, nan]"),
        ("inf", 12, "observation 12 contains inf: [inf, inf, inf, inf]"),
        ("inf-reward", 12, "the reward of step 12 is inf (not finite)"),
        ("nan-reward", 12, "the reward of step 12 is NaN"),
        ("reset", 0, "env.reset raised ValueError: no valid initial state"),
        ("nan-then-raise", 12, "observation 12 contains NaN: [nan, nan, nan, nan]"),  # the earliest fault
    ],
)
@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")  # the policy acting on inf
def test_nan_observations_rewards_and_reset_errors_are_faults_at_the_step_they_happen(
    cartpole_policy, mode, step, problem
):
    spec = glitchy_spec(mode)
    simulator = spec.simulator()
    actor = cartpole_policy.bind(simulator.env.observation_space, simulator.env.action_space)
    params = {"masspole": 0.1, "length": 0.5, "glitch": 0.95}
    with pytest.raises(EnvironmentFault) as info:
        simulator.rollout(actor, params, seed=7 if mode == "reset" else 0)
    assert (info.value.step, info.value.problem, info.value.params) == (step, problem, params)
    where = "in reset" if step == 0 else f"at step {step}"
    assert str(info.value).startswith(
        f"safety spec 'test_upright': the environment failed {where} of the rollout"
    )
    trajectory = simulator.rollout(actor, {**params, "glitch": 0.5}, seed=1)  # the same env, still usable
    assert len(trajectory) > step


FAULT_SPECS = """
@safety_spec(env=lambda: Glitchy("raise", 0.9, upper=0.97), bounds=HEAVY, setup=set_glitch, budget=30, seed=3)
def test_env_raises(trajectory):
    return {"angle": 0.2 - np.abs(trajectory.signal("theta")).max()}

@safety_spec(env=lambda: Glitchy("nan", 0.9, upper=0.97), bounds=HEAVY, setup=set_glitch, budget=30, seed=3)
def test_env_nan(trajectory):
    return {"angle": 0.2 - np.abs(trajectory.signal("theta")).max()}
"""


def test_an_environment_fault_is_a_failing_spec_naming_params_step_and_exception(
    pytester, cartpole_policy_path, tmp_path
):
    import inspect

    header = "import gymnasium as gym\nimport numpy as np\nfrom pytest_policysafety import safety_spec\n\n"
    pytester.makepyfile(
        test_specs=header
        + "\n".join(inspect.getsource(f) for f in (Glitchy, set_glitch))
        + f"\nHEAVY = {HEAVY!r}\n"
        + FAULT_SPECS
    )
    report = tmp_path / "report.json"
    result = pytester.runpytest(f"--policy={cartpole_policy_path}", f"--safety-report={report}")
    result.assert_outcomes(failed=2)
    result.stdout.fnmatch_lines(
        [
            '>*raise RuntimeError("simulator diverged")',
            "E               RuntimeError: simulator diverged",
            "The above exception was the direct cause of the following exception:",
            "E   *SafetySpecFailure: safety spec 'test_env_raises': the environment failed at step 12 of the "
            "rollout with params {'masspole': *, 'length': *, 'glitch': *} (seed 3): env.step raised "
            "RuntimeError: simulator diverged (rollout * of the search); * failing rollouts of * before it",
            "*The search stopped at this environment fault: a finding about these parameters, kept with the * "
            "rollouts before it (traceback of the RuntimeError above):",
            "*Most severe counterexample (rollout * of *):",
        ]
    )
    result.stdout.fnmatch_lines(
        ["*safety spec 'test_env_nan': the environment failed at step 12 *: observation 12 contains NaN*"]
    )
    specs = {s["nodeid"].split("::")[1]: s for s in json.loads(report.read_text())["specs"]}
    for spec in specs.values():
        fault = spec["environment_fault"]
        assert spec["outcome"] == "failed" and fault["step"] == 12 and 0.9 < fault["params"]["glitch"] < 0.97
        assert spec["evaluations"] == len(spec["history"]) == fault["evaluation"] - 1
        assert spec["failing_evaluations"] > 0 and spec["counterexamples"]  # found before the fault, kept


def test_params_given_to_replay_must_match_the_bounds(cartpole_policy):
    @safety_spec(env="CartPole-v1", bounds={"masspole": (0.05, 0.15), "state": [(-0.05, 0.05)] * 4})
    def test_spec(trajectory):
        return 1.0

    from pytest_policysafety import SpecError

    for params, problem in [
        ({"masspole": 0.1}, r"missing \['state'\]"),
        ({"masspole": 0.1, "state": [0.0] * 3}, r"params\['state'\] must be a list of 4 numbers"),
        ({"masspole": 0.1, "state": [0.0] * 4, "wind": 1.0}, r"unknown \['wind'\]"),
        ({"masspole": 0.3, "state": [0.0] * 4}, "lie outside the bounds"),
    ]:
        with pytest.raises(SpecError, match=problem):
            replay(test_spec, cartpole_policy, params)


def test_spec_errors_are_errors_under_xdist_too(pytester, cartpole_policy_path):
    pytest.importorskip("xdist")
    pytester.makepyfile(
        test_specs="""
        from pytest_policysafety import safety_spec

        @safety_spec(env="CartPole-v1", bounds={"masspole": (0.2, 0.1)})
        def test_malformed(trajectory):
            return 1.0

        @safety_spec(env="CartPole-v1", bounds={"masspole": (0.05, 0.15)}, budget=2)
        def test_raises(trajectory):
            raise KeyError("theta")

        @safety_spec(env="CartPole-v1", bounds={"masspole": (0.05, 0.15)}, budget=2)
        def test_good(trajectory):
            return 1.0
        """
    )
    result = pytester.runpytest_subprocess(f"--policy={cartpole_policy_path}", "-n", "2")
    result.assert_outcomes(passed=1, errors=2)
    result.stdout.fnmatch_lines(
        [
            "*ERROR at call of test_malformed*",
            "E   *SpecError: safety spec 'test_malformed': bounds for 'masspole' need low < high, got (0.2, 0.1)",
        ]
    )
    result.stdout.fnmatch_lines(["*ERROR at call of test_raises*", "E       KeyError: 'theta'"])


# Faults after the search: shrinking, certification, store replay. One rule for every phase: a
# fault is a finding recorded with its params and phase, and nothing found before it is lost.


class RaisesAtNominalLength(gym.Wrapper):
    """CartPole whose step raises when the pole has exactly its nominal length, 0.5: a value the
    search never draws but the shrinker tries first."""

    def __init__(self):
        super().__init__(gym.make("CartPole-v1"))

    def step(self, action):
        if self.env.unwrapped.length == 0.5:
            raise RuntimeError("diverged at the nominal length")
        return self.env.step(action)


class RaisesAtReset(gym.Wrapper):
    """CartPole whose ``at``-th reset (counted per instance) raises."""

    def __init__(self, at):
        super().__init__(gym.make("CartPole-v1"))
        self.at, self.resets = at, 0

    def reset(self, **kwargs):
        self.resets += 1
        if self.resets == self.at:
            raise RuntimeError(f"reset {self.at} failed")
        return self.env.reset(**kwargs)


def _angle(trajectory):
    return {
        "angle": 0.1 - np.abs(trajectory.observations[:, 2]).max(),
        "position": 2.4 - np.abs(trajectory.observations[:, 0]).max(),
    }


def test_a_fault_while_shrinking_is_recorded_and_the_shrinker_keeps_its_best_failing_point(cartpole_policy):
    bounds = {"masspole": (0.05, 0.25), "length": (0.4, 0.75)}
    faulty = safety_spec(  # CartPole's own nominal values (a callable env has no adapter to tell them)
        env=RaisesAtNominalLength,
        bounds=bounds,
        budget=16,
        horizon=200,
        nominal={"masspole": 0.1, "length": 0.5},
    )(_angle).safety_spec
    clean = safety_spec(env="CartPole-v1", bounds=bounds, budget=16, horizon=200)(_angle).safety_spec
    result = find_counterexamples(faulty, cartpole_policy)
    reference = find_counterexamples(clean, cartpole_policy)
    # the search is untouched (the fault only happens where the shrinker looks)
    assert [e.params for e in result.evaluations] == [e.params for e in reference.evaluations]
    assert result.fault is None and result.failures
    assert result.faults and {f.phase for f in result.faults} == {"shrinking"}
    assert all(f.params["length"] == 0.5 for f in result.faults)
    assert len({json.dumps(f.params) for f in result.faults}) == len(result.faults)  # each point run once
    assert result.to_json()["environment_faults"][0]["phase"] == "shrinking"
    shrunk = result.shrunk
    assert shrunk is not None and shrunk.params["length"] != 0.5 and min(shrunk.robustness.values()) < 0
    start = result.most_severe.params
    assert abs(shrunk.params["masspole"] - 0.1) <= abs(start["masspole"] - 0.1)
    _, again = replay(faulty, cartpole_policy, shrunk.params)
    assert again == shrunk.robustness


def test_a_fault_in_certification_is_a_finding_of_that_certification_rollout(cartpole_policy):
    spec = safety_spec(
        env=lambda: RaisesAtReset(at=7),
        bounds={"masspole": (0.05, 0.15)},
        budget=4,
        horizon=50,
        setup=lambda env, params: None,
    )(lambda trajectory: 1.0)
    result = find_counterexamples(spec.safety_spec, cartpole_policy, certify=0.05)
    assert len(result.evaluations) == 4 and not result.passed and result.certificate is None
    fault = result.fault
    assert (fault.phase, fault.evaluation, fault.step) == ("certification", 3, 0)
    assert "reset 7 failed" in fault.problem
    assert result.to_json()["environment_fault"]["phase"] == "certification"


STORE_FAULT_SPEC = """
import numpy as np
from pytest_policysafety import safety_spec

@safety_spec(env="CartPole-v1", bounds={"masspole": (0.05, 0.25), "length": (0.4, 0.75)}, budget=8)
def test_upright(trajectory):
    return 0.2 - np.abs(trajectory.signal("theta")).max()
"""


def test_a_stored_entry_whose_replay_faults_is_a_finding_not_a_traceback(
    pytester, cartpole_policy_path, tmp_path
):
    pytester.makepyfile(test_specs=STORE_FAULT_SPEC)
    stored = pytester.path / ".policysafety" / "test_specs" / "test_upright.json"
    stored.parent.mkdir(parents=True)
    entries = [
        {"params": {"masspole": 0.1, "length": 0.5}, "episode_seed": 0},
        {"params": {"masspole": 0.2, "length": 0.7}, "episode_seed": -1},  # reset(seed=-1) raises
    ]
    stored.write_text(json.dumps({"format": 1, "counterexamples": entries}))
    report = tmp_path / "report.json"
    result = pytester.runpytest(f"--policy={cartpole_policy_path}", f"--safety-report={report}")
    result.assert_outcomes(failed=1)
    result.stdout.fnmatch_lines(
        [
            "E   *SafetySpecFailure: safety spec 'test_upright': the environment failed in reset of the rollout "
            "with params {'masspole': 0.2, 'length': 0.7} (seed -1): env.reset raised Error: Seed must be "
            "greater or equal to zero, actual value: -1 (stored counterexample 2 in .policysafety*); 0 of 2 "
            "stored counterexamples still fail, 1 met an environment fault; no search was run",
            "*Stored counterexample 2 met an environment fault when replayed, a finding (it stays in the store)*",
        ]
    )
    out = result.stdout.str()
    assert "store.py" not in out and "spec_item.py" not in out and "rollout.py" not in out
    (record,) = json.loads(report.read_text())["specs"]
    assert record["outcome"] == "failed" and record["environment_fault"]["phase"] == "store replay"
    assert record["store"]["faults"] == 1 and record["store"]["replayed"] == 1
    assert len(json.loads(stored.read_text())["counterexamples"]) == 2  # kept, and nothing was searched


RUN_TIME_INPUT = """
from pytest_policysafety import safety_spec

OK = {"masspole": (0.05, 0.15)}
calls = []

@safety_spec(env="nosuchpkg:Foo-v0", bounds={"wind": (0.0, 1.0)}, setup=lambda env, params: None, budget=2)
def test_no_such_package(trajectory):
    return 1.0

@safety_spec(env="CartPole-v1", bounds=OK, env_kwargs={"bogus": 1}, budget=2)
def test_bad_env_kwargs(trajectory):
    return 1.0

@safety_spec(env="CartPole-v1", bounds=OK, budget=4, horizon=20)
def test_predicates_in_another_order(trajectory):
    calls.append(1)
    scores = {"angle": 1.0, "position": 2.0}
    return scores if len(calls) % 2 else dict(reversed(scores.items()))
"""


def test_an_unknown_env_module_and_bad_env_kwargs_are_one_line_spec_errors(pytester, cartpole_policy_path):
    pytester.makepyfile(test_specs=RUN_TIME_INPUT)
    result = pytester.runpytest(f"--policy={cartpole_policy_path}", "--safety-store=none")
    result.assert_outcomes(passed=1, errors=2)
    result.stdout.fnmatch_lines(
        [
            "E   *SpecError: safety spec 'test_no_such_package': cannot make environment 'nosuchpkg:Foo-v0': "
            "ModuleNotFoundError: No module named 'nosuchpkg'*",
            "E   *SpecError: safety spec 'test_bad_env_kwargs': cannot make environment 'CartPole-v1' with "
            "env_kwargs {'bogus': 1}: TypeError: *unexpected keyword argument 'bogus'*",
        ]
    )
    out = result.stdout.str()
    assert "rollout.py" not in out and "gymnasium/envs/registration.py" not in out


def _device_node(path):
    """A character device at ``path`` with /dev/null's numbers (1, 3); skips without CAP_MKNOD."""
    try:
        os.mknod(path, 0o666 | stat.S_IFCHR, os.makedev(1, 3))
    except PermissionError:
        pytest.skip("creating a device node needs root (CAP_MKNOD)")


@pytest.mark.parametrize(
    ("option", "problem"),
    [
        (
            "--safety-report=/proc/report.json",
            "--safety-report /proc/report.json does not exist: a process's descriptor (/dev/fd, /proc) is "
            "written into only when it is there",
        ),
        (
            "--safety-artifacts=/proc/artifacts",
            "--safety-artifacts /proc/artifacts cannot be written: nothing can be created in /proc (*)",
        ),
        (
            "--safety-artifacts=afile",
            "--safety-artifacts must be a directory (it is created if missing), but */afile is a file",
        ),
    ],
)
def test_a_report_or_artifacts_path_that_cannot_be_written_stops_the_session_before_any_work(
    pytester, cartpole_policy_path, option, problem
):
    # before: the search ran, and the write failed at its end (the artifacts as a traceback in
    # place of the spec's failure; the report as a traceback after the whole session)
    pytester.makepyfile(test_specs=STORE_FAULT_SPEC)
    (pytester.path / "afile").write_text("")
    result = pytester.runpytest(f"--policy={cartpole_policy_path}", option)
    assert result.ret == pytest.ExitCode.USAGE_ERROR
    result.stderr.fnmatch_lines([f"ERROR: {problem}"])
    result.stdout.no_fnmatch_line("*collected*")


def test_a_report_to_dev_stdout_redirected_to_a_log_is_appended_to_it_and_the_log_kept(
    pytester, cartpole_policy_path, tmp_path
):
    # /dev/stdout leads to the log file then: replacing that file (as the atomic write did, as
    # root) left the shell writing pytest's output into a deleted file and the log holding only
    # the report; under a non-root user the probe of /dev refused the path
    pytester.makepyfile(test_specs=STORE_FAULT_SPEC)
    log = tmp_path / "out.log"
    with log.open("w") as out:
        inode = os.fstat(out.fileno()).st_ino
        subprocess.run(
            [sys.executable, "-m", "pytest", "-p", "no:cacheprovider", f"--policy={cartpole_policy_path}",
             "--safety-store=none", "--safety-report=/dev/stdout"],
            cwd=pytester.path, stdout=out, stderr=subprocess.STDOUT, timeout=120, check=False,
        )  # fmt: skip
    text = log.read_text()
    assert log.stat().st_ino == inode  # the same file, not one put in its place
    start = text.index('{\n "policy"')
    report, _ = json.JSONDecoder().raw_decode(text[start:])
    assert report["specs"][0]["nodeid"].endswith("test_upright")
    assert "test_specs.py F" in text[:start] and "1 failed" in text[start:]  # pytest's output, around it


def test_a_report_and_a_store_in_dev_shm_are_replaced_atomically_like_any_other_file(
    pytester, cartpole_policy_path
):
    # /dev/shm is a plain tmpfs folder: its files must be replaced, not appended to (an appended
    # store file would hold two JSON documents)
    if not os.path.isdir("/dev/shm"):
        pytest.skip("no /dev/shm here")
    folder = Path(tempfile.mkdtemp(dir="/dev/shm"))
    try:
        pytester.makepyfile(test_specs=STORE_FAULT_SPEC)
        options = [f"--safety-report={folder}/r.json", f"--safety-store={folder}/store"]
        for _ in range(2):
            pytester.runpytest(f"--policy={cartpole_policy_path}", *options)
            assert json.loads((folder / "r.json").read_text())["specs"]  # one document, not two
        (stored,) = (folder / "store").rglob("*.json")
        assert json.loads(stored.read_text())["counterexamples"]
    finally:
        shutil.rmtree(folder)


def test_a_report_to_a_named_pipe_nobody_reads_is_said_at_once_instead_of_hanging(
    pytester, cartpole_policy_path, tmp_path
):
    pytester.makepyfile(
        test_specs="""
from pytest_policysafety import safety_spec

@safety_spec(env="CartPole-v1", bounds={"masspole": (0.05, 0.25)}, budget=3)
def test_always_fine(trajectory):
    return 1.0
"""
    )
    pipe = tmp_path / "pipe"
    os.mkfifo(pipe)
    result = pytester.runpytest_subprocess(
        f"--policy={cartpole_policy_path}", f"--safety-report={pipe}", timeout=120
    )
    result.stdout.fnmatch_lines([f"--safety-report {pipe} could not be written: No such device or address*"])
    assert result.ret == pytest.ExitCode.USAGE_ERROR  # every spec passed, and the report is missing


def test_help_does_not_probe_an_ini_files_output_paths(pytester):
    # a path meant for CI (where /proc/ci stands for a folder this machine lacks) must not stop
    # pytest --help here; a run still checks it
    pytester.makeini(
        "[pytest]\nsafety_report = /proc/ci/report.json\nsafety_artifacts = /proc/ci/artifacts\n"
    )
    assert pytester.runpytest("--help").ret == pytest.ExitCode.OK
    result = pytester.runpytest()
    assert result.ret == pytest.ExitCode.USAGE_ERROR
    result.stderr.fnmatch_lines(["ERROR: --safety-report /proc/ci/report.json does not exist*"])


def test_a_report_or_artifacts_folder_gone_during_the_run_is_said_and_the_verdicts_stand(
    pytester, cartpole_policy_path
):
    # the folders are fine at the start; a conftest replaces each by a file once the spec has
    # run, before its artifacts and the session's report are written: real OSErrors at the end
    pytester.makepyfile(test_specs=STORE_FAULT_SPEC)
    pytester.makeconftest(
        """
import shutil
from pathlib import Path

import pytest


def _block(folder):
    shutil.rmtree(folder, ignore_errors=True)
    Path(folder).write_text("")


@pytest.hookimpl(wrapper=True)
def pytest_pyfunc_call(pyfuncitem):
    _block("artifacts")
    return (yield)


def pytest_sessionfinish(session):
    _block("reports")
"""
    )
    (pytester.path / "artifacts").mkdir()
    (pytester.path / "reports").mkdir()
    options = ["--safety-artifacts=artifacts", "--safety-report=reports/r.json", "--safety-store=none"]
    result = pytester.runpytest(f"--policy={cartpole_policy_path}", *options)
    out = result.stdout.str()
    # the spec's own failure, its counterexample and notes, not an OSError in its place
    result.assert_outcomes(failed=1)
    result.stdout.fnmatch_lines(
        [
            "*SafetySpecFailure: safety spec 'test_upright' violated*",
            "*ArtifactWarning: could not write the artifacts of test_specs.py::test_upright: *",
            "--safety-report */reports/r.json could not be written: *",
        ]
    )
    assert "Traceback" not in out and "JSON report:" not in out
    assert result.ret == pytest.ExitCode.TESTS_FAILED  # the verdict's status, kept
    # when every spec passed, the status says the report is missing: a CI gate must not go green
    pytester.makepyfile(
        test_specs="""
from pytest_policysafety import safety_spec

@safety_spec(env="CartPole-v1", bounds={"masspole": (0.05, 0.25)}, budget=3)
def test_always_fine(trajectory):
    return 1.0
"""
    )
    (pytester.path / "reports").unlink()
    (pytester.path / "reports").mkdir()
    result = pytester.runpytest(f"--policy={cartpole_policy_path}", "--safety-report=reports/r.json")
    result.assert_outcomes(passed=1)
    result.stdout.fnmatch_lines(["--safety-report */reports/r.json could not be written: *"])
    assert result.ret == pytest.ExitCode.USAGE_ERROR


def test_a_report_into_a_device_a_pipe_or_through_a_link_is_written_there_and_replaces_none(
    pytester, cartpole_policy_path, tmp_path
):
    # --safety-report=/dev/null (no report kept) and /dev/stdout (the report piped on): an atomic
    # replace put a regular file in the device's place, which as root broke /dev/null for every
    # process on the machine; a device node in tmp_path stands in for it here
    pytester.makepyfile(test_specs=STORE_FAULT_SPEC)
    run = [f"--policy={cartpole_policy_path}", "--safety-store=none"]  # the spec fails: a report to write
    device = tmp_path / "null"
    _device_node(device)
    result = pytester.runpytest(*run, f"--safety-report={device}")
    assert result.ret == pytest.ExitCode.TESTS_FAILED, result.stdout.str()
    assert stat.S_ISCHR(device.stat().st_mode)  # still the device, nothing left beside it
    assert sorted(p.name for p in tmp_path.iterdir()) == ["null"]
    # a named pipe: the report is written into it, for the reader at its other end
    pipe = tmp_path / "pipe"
    os.mkfifo(pipe)
    read: list[str] = []
    reader = threading.Thread(target=lambda: read.append(pipe.read_text()))
    reader.start()
    result = pytester.runpytest(*run, f"--safety-report={pipe}")
    reader.join(timeout=60)
    assert result.ret == pytest.ExitCode.TESTS_FAILED and stat.S_ISFIFO(pipe.stat().st_mode)
    assert json.loads(read[0])["specs"][0]["nodeid"].endswith("test_upright")
    # a link stays a link: the file it points to gets the report
    (tmp_path / "reports").mkdir()
    link = tmp_path / "report.json"
    link.symlink_to(tmp_path / "reports" / "latest.json")
    result = pytester.runpytest(*run, f"--safety-report={link}")
    assert result.ret == pytest.ExitCode.TESTS_FAILED and link.is_symlink()
    assert json.loads((tmp_path / "reports" / "latest.json").read_text())["specs"]
    assert sorted(p.name for p in (tmp_path / "reports").iterdir()) == ["latest.json"]


def test_links_that_lead_nowhere_are_named_before_any_spec_runs_and_none_is_replaced(
    pytester, cartpole_policy_path, tmp_path
):
    # a loop of links: the report's atomic replace put a file in the link's place, --refine-out's
    # Path.resolve raised an INTERNALERROR, and the store and the artifacts failed at the spec's
    # end (the store as an OSError in place of its verdict); a link to a missing target as a
    # directory option: its folder cannot be made there (the store failed at the spec's end)
    pytester.makepyfile(test_specs=STORE_FAULT_SPEC)
    loop, gone = tmp_path / "loop", tmp_path / "gone"
    loop.symlink_to(loop)
    gone.symlink_to(tmp_path / "missing" / "folder")
    run = [f"--policy={cartpole_policy_path}"]
    cases = {
        (
            f"--safety-report={loop}",
        ): f"--safety-report {loop} cannot be written: {loop} is a symbolic link loop",
        (f"--safety-report={loop}/r.json",): f"--safety-report {loop}/r.json cannot be written: {loop} is a "
        "symbolic link loop",
        (f"--safety-store={loop}",): "--safety-store must be a directory (it is created if missing), but "
        f"{loop} is a symbolic link loop",
        (f"--safety-store={gone}",): "--safety-store must be a directory (it is created if missing), but "
        f"{gone} is a symbolic link to {tmp_path}/missing/folder, which does not exist",
        (f"--safety-artifacts={gone}",): "--safety-artifacts must be a directory (it is created if missing), "
        f"but {gone} is a symbolic link to {tmp_path}/missing/folder, which does not exist",
        ("--refine", f"--refine-out={loop}"): f"--refine-out {loop} cannot be written: {loop} is a symbolic "
        "link loop",
        ("--refine", f"--refine-out={loop}/best.zip"): f"--refine-out {loop}/best.zip cannot be written: "
        f"{loop} is a symbolic link loop",
    }
    for args, message in cases.items():
        result = pytester.runpytest(*run, *args)
        assert result.ret == pytest.ExitCode.USAGE_ERROR, args
        result.stderr.fnmatch_lines([f"ERROR: {message}"])
        assert "Traceback" not in result.stderr.str() + result.stdout.str()
    assert loop.is_symlink() and gone.is_symlink() and not (tmp_path / "missing").exists()
    # a policy there: the spec's error names the link, not only a missing file
    result = pytester.runpytest(f"--policy={loop}")
    result.stdout.fnmatch_lines([f"*PolicyError: {loop}: no such policy file (a symbolic link loop)"])
    result = pytester.runpytest(f"--policy={loop}/cartpole.zip")
    result.stdout.fnmatch_lines(
        [f"*PolicyError: {loop}/cartpole.zip: no such policy file (a symbolic link loop on its way)"]
    )
    # --help checks no output path: an ini file's, meant for CI, may be anything on this machine
    pytester.makeini(f"[pytest]\nsafety_report = {loop}\nsafety_store = {gone}\nsafety_artifacts = {loop}\n")
    result = pytester.runpytest("--help")
    assert result.ret == pytest.ExitCode.OK and "--safety-report" in result.stdout.str()
    # a file option's folder that links to a missing one is followed, as a link to a file is:
    # the write makes the target's folders, and the link stays
    (pytester.path / "tox.ini").unlink()  # makeini writes tox.ini
    result = pytester.runpytest(*run, "--safety-store=none", f"--safety-report={gone}/r.json")
    assert result.ret == pytest.ExitCode.TESTS_FAILED, result.stdout.str()
    assert json.loads((tmp_path / "missing" / "folder" / "r.json").read_text())["specs"]
    assert gone.is_symlink()


def test_a_report_path_that_is_a_directory_and_a_store_that_is_a_file_are_usage_errors(
    pytester, cartpole_policy_path, tmp_path
):
    pytester.makepyfile(test_specs=STORE_FAULT_SPEC)
    folder = tmp_path / "reports"
    folder.mkdir()
    result = pytester.runpytest(f"--policy={cartpole_policy_path}", f"--safety-report={folder}")
    assert result.ret == pytest.ExitCode.USAGE_ERROR
    result.stderr.fnmatch_lines([f"ERROR: --safety-report must be a file path, but {folder} is a directory"])
    assert list(folder.iterdir()) == []  # no stray temporary file
    afile = tmp_path / "store.json"
    afile.write_text("{}")
    for store in (afile, afile / "below"):
        result = pytester.runpytest(f"--policy={cartpole_policy_path}", f"--safety-store={store}")
        assert result.ret == pytest.ExitCode.USAGE_ERROR
        result.stderr.fnmatch_lines(
            [f"ERROR: --safety-store must be a directory (it is created if missing), but {afile} is a file"]
        )
