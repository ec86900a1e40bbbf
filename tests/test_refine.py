"""Refinement parts on CartPole and one real end-to-end refinement through pytest --refine."""

import copy
import hashlib
import json
import stat

import gymnasium as gym
import numpy as np
import pytest
import torch

from pytest_policysafety import (
    SearchInterrupted,
    find_counterexamples,
    interpolated,
    load_policy,
    piecewise_constant,
    safety_spec,
)
from pytest_policysafety.refine.algorithm import SpecFailures, refine_policy
from pytest_policysafety.refine.correction import (
    CorrectionData,
    clipped_objective,
    correct,
    reference_samples,
)
from pytest_policysafety.refine.distance import trajectory_distance, variation_distance
from pytest_policysafety.refine.evidence import (
    nominal_states_and_reward,
    replay_known,
    reward_shortfall,
)
from pytest_policysafety.refine.network import export, save, to_network
from pytest_policysafety.refine.replay import ReplayMismatch, replay_to
from pytest_policysafety.refine.session import interrupted_message, stored_known
from pytest_policysafety.refine.settings import RefineSettings
from pytest_policysafety.refine.subpolicy import (
    SUBPOLICY_ENVS,
    Start,
    StartsBeforeSaddle,
    deterministic_actor,
    train_subpolicy,
)
from pytest_policysafety.rollout import Simulator
from pytest_policysafety.store import spec_file

HEAVY = {
    "masspole": (0.05, 0.25),
    "length": (0.4, 0.75),
    "force_mag": (7.0, 12.0),
    "state": [(-0.05, 0.05)] * 4,
}


@safety_spec(env="CartPole-v1", bounds=HEAVY, budget=30, shrink_budget=5)
def upright(trajectory):
    return 0.2 - np.abs(trajectory.signal("theta")).max()


@pytest.fixture(scope="module")
def failures(cartpole_policy):
    result = find_counterexamples(upright.safety_spec, cartpole_policy, seed=0)
    assert result.counterexamples and all(c.saddle_step for c in result.counterexamples)
    return result.counterexamples


def simulator():
    spec = upright.safety_spec
    return Simulator(spec.name, spec.env, spec.space)


def test_replay_reaches_the_recorded_state_bit_for_bit(failures):
    failure = failures[0]
    sim = simulator()
    steps = failure.saddle_step - 1
    episode = replay_to(sim, failure.trajectory, steps)
    assert np.array_equal(episode.observation, failure.trajectory.observations[steps])
    # the environment really is in that state: one more recorded action gives the next observation
    assert np.array_equal(
        episode.step(failure.trajectory.actions[steps])[0], failure.trajectory.observations[steps + 1]
    )


def test_replay_of_a_tampered_record_is_refused(failures):
    trajectory = failures[0].trajectory
    tampered = trajectory.observations.copy()
    tampered[3, 0] += 1e-3
    from dataclasses import replace

    with pytest.raises(ReplayMismatch, match="step 3"):
        replay_to(simulator(), replace(trajectory, observations=tampered), 5)


def test_an_interrupt_in_a_re_check_search_is_reported_by_its_signal_and_spec(cartpole_policy):
    result = find_counterexamples(upright.safety_spec, cartpole_policy, budget=3, seed=0)
    stop = SearchInterrupted(result, "SIGTERM")
    assert interrupted_message(stop, [{"iteration": 1}], 3) == (
        "refinement interrupted by SIGTERM in round 2 of 3 (in a re-check search of 'upright'), so no "
        "policy was written (1 round finished, none passed)"
    )
    assert interrupted_message(SearchInterrupted(result), [], 3).startswith(
        "refinement interrupted by Ctrl-C in"
    )
    assert interrupted_message(KeyboardInterrupt("SIGTERM"), [], 1) == (
        "refinement interrupted by SIGTERM in round 1 of 1, so no policy was written"
    )
    # with tries: a round kept after its first try names the try the stop came in
    partial = [
        {"iteration": 1},
        {"iteration": 2, "tries": [{"try": 2}], "interrupted": True, "interrupted_try": 3},
    ]
    assert interrupted_message(KeyboardInterrupt("SIGTERM"), partial, 3, tries=3) == (
        "refinement interrupted by SIGTERM in round 2 of 3, try 3 of 3, so no policy was written "
        "(1 round finished, none passed)"
    )
    # after every round: the candidates were being judged on every failure known at the end
    assert interrupted_message(KeyboardInterrupt(), [{"iteration": 1}, {"iteration": 2}], 2, tries=2) == (
        "refinement interrupted by Ctrl-C while judging the candidates on every failure known at the "
        "end, so no policy was written (2 rounds finished, none passed)"
    )
    # between two rounds, as the finished round's candidates are scored for the next one's choice
    scoring = [{"iteration": 1, "interrupted_scoring": True}]
    assert interrupted_message(KeyboardInterrupt("SIGTERM"), scoring, 3) == (
        "refinement interrupted by SIGTERM after round 1 of 3, while scoring its candidates on every "
        "failure known at its end, so no policy was written (1 round finished, none passed)"
    )
    assert interrupted_message(KeyboardInterrupt(), [], 3, tries=2).startswith(
        "refinement interrupted by Ctrl-C in round 1 of 3, try 1 of 2, so"
    )


def test_replaying_known_failures_fails_each_on_the_policy_that_failed_it_and_not_a_passing_point(
    failures, cartpole_policy
):
    spec = upright.safety_spec
    known = [(c.params, int(c.trajectory.seed)) for c in failures]
    nominal = spec.space.to_params(spec.nominal)  # the default pole and push: the policy keeps it up
    assert replay_known(spec, cartpole_policy, [*known, (nominal, 0)]) == [True] * len(known) + [False]


def test_the_store_s_entries_that_fit_the_bounds_join_the_known_failures(failures, tmp_path):
    spec = upright.safety_spec
    inside = {**failures[0].params, "state": list(failures[0].params["state"])}
    outside = {**inside, "length": 2.0}  # beyond the spec's bounds: the store keeps it, refinement skips it
    other = {"wind_power": 3.0}  # another spec's parameters
    path = spec_file(tmp_path, "t.py::upright")
    path.parent.mkdir(parents=True)
    entries = [{"params": p, "episode_seed": 7} for p in (inside, outside, other)]
    path.write_text(json.dumps({"counterexamples": entries}))
    known = stored_known(str(tmp_path), "t.py::upright", spec)
    assert [seed for _, seed in known] == [7] and known[0][0]["length"] == inside["length"]
    assert stored_known(None, "t.py::upright", spec) == []
    assert stored_known(str(tmp_path), "t.py::other", spec) == []  # no file


def test_clipped_objective_pulls_towards_the_reference_action_and_stops_at_the_clip():
    logits = torch.zeros(1, 2, requires_grad=True)  # pi_theta(a=1 | s) = 0.5
    reference = torch.log(torch.tensor([0.4]))  # pi_c(a=1 | s) = 0.4: r = 1.25 > 1 + 0.2
    log_prob = torch.distributions.Categorical(logits=logits).log_prob(torch.tensor([1]))
    clipped_objective(log_prob, reference, clip=0.2).backward()
    assert torch.all(logits.grad == 0)  # past the clip: no gradient

    logits = torch.zeros(1, 2, requires_grad=True)
    reference = torch.log(torch.tensor([0.9]))  # r = 0.56: inside, pull towards a = 1
    log_prob = torch.distributions.Categorical(logits=logits).log_prob(torch.tensor([1]))
    (-clipped_objective(log_prob, reference, clip=0.2)).backward()
    assert logits.grad[0, 1] < 0 < logits.grad[0, 0]  # gradient descent raises the logit of a = 1


def test_continuous_ratio_is_one_where_pi_theta_s_mean_is_pi_c_s_whatever_pi_c_s_std(pendulum_sb3_path):
    old = to_network(load_policy(pendulum_sb3_path), gym.make("Pendulum-v1").action_space)
    states = torch.as_tensor(np.random.default_rng(0).uniform(-1, 1, (64, 3)), dtype=torch.float32)
    with torch.no_grad():
        mean = old(states)
    trained_std = torch.full_like(mean, 0.05)  # PPO shrank pi_c's std; pi_theta keeps pi_old's
    subpolicy = torch.distributions.Normal(mean, trained_std)
    draws = reference_samples(subpolicy, old, samples=50)
    actions = torch.cat([a for a, _ in draws])
    reference = torch.cat([lp for _, lp in draws])
    with torch.no_grad():
        ratio = torch.exp(old.log_prob(states.repeat(50, 1), actions) - reference)
    torch.testing.assert_close(ratio, torch.ones_like(ratio))
    # the actions spread with pi_old's std, not pi_c's, so the ratio's clip bounds each sample's pull
    spread = float((actions - mean.repeat(50, 1)).std())
    assert spread == pytest.approx(float(torch.exp(old.log_std)), rel=0.1)


@pytest.mark.parametrize("env_id", ["CartPole-v1", "Pendulum-v1"])
def test_the_sub_policy_s_numpy_actor_acts_as_sb3_s_deterministic_predict(env_id):
    from stable_baselines3 import PPO

    env = gym.make(env_id)
    model = PPO("MlpPolicy", env, seed=3, device="cpu", policy_kwargs={"activation_fn": torch.nn.ReLU})
    with torch.no_grad():  # move the weights off their initialisation, the mean far past the bounds
        for p in model.policy.parameters():
            p.mul_(3.0)
    actor = deterministic_actor(model, env)
    for obs in np.random.default_rng(0).uniform(-2, 2, (200, *env.observation_space.shape)):
        obs = obs.astype(np.float32)
        expected, _ = model.predict(obs, deterministic=True)
        np.testing.assert_allclose(
            np.asarray(actor(obs), dtype=float), np.asarray(expected, dtype=float), atol=1e-5
        )


def test_sub_policy_episodes_carry_their_real_flags(failures):
    failure = next(c for c in failures if c.trajectory.terminated)  # the pole fell: CartPole ended it
    record = failure.trajectory
    env = StartsBeforeSaddle([Start(upright.safety_spec, record, failure.saddle_step)], beta=1.0, window=5)
    env.begin(env.starts[0], failure.saddle_step - 1)
    assert not env.episode().terminated
    flags = []
    for action in record.actions[failure.saddle_step - 1 :]:
        *_, terminated, truncated, _ = env.step(action)
        flags.append((terminated, truncated))
    episode = env.episode()
    assert np.array_equal(episode.observations, record.observations)
    assert (episode.terminated, episode.truncated) == flags[-1] == (True, False)


def test_pi_c_s_shaping_sums_to_beta_times_the_violation_in_units_of_the_scale(failures):
    """Replaying a failure's own actions from a pre-saddle state: the shaped rewards exceed the
    environment's by beta * (min(0, rho_T) - min(0, rho_start)) / s, paid where the violation
    deepens (the module docstring's formula)."""
    spec = upright.safety_spec
    failure = next(c for c in failures if c.saddle_step > 3)
    record, start_step = failure.trajectory, failure.saddle_step - 3
    start = Start(spec, record, failure.saddle_step, scale=0.02)
    env = StartsBeforeSaddle([start], beta=2.0, window=5)
    env.begin(start, start_step)
    paid = []
    for t, action in enumerate(record.actions[start_step:], start_step):
        _, shaped, *_ = env.step(action)
        paid.append(shaped - record.rewards[t])
    rho_start, rho_end = spec.prefix_robustness(record.prefix(start_step)), spec.prefix_robustness(record)
    assert rho_end < 0 < rho_start
    assert sum(paid) == pytest.approx(2.0 * rho_end / 0.02)
    holding = failure.saddle_step - start_step - 1  # steps whose prefixes still satisfy the spec
    assert paid[:holding] == [0.0] * holding and all(p <= 1e-12 for p in paid)


def test_the_critic_warm_up_holds_pi_c_s_actor_at_pi_old_while_its_value_function_learns(
    failures, cartpole_policy
):
    starts = [Start(upright.safety_spec, c.trajectory, c.saddle_step) for c in failures]
    envs = [StartsBeforeSaddle(starts, beta=1.0, window=5) for _ in range(SUBPOLICY_ENVS)]
    init = to_network(cartpole_policy, envs[0].action_space)

    def weights(model):
        return {k: v.clone() for k, v in model.policy.state_dict().items()}

    untrained = weights(train_subpolicy(envs, 0, 0, init=init))
    warmed = weights(train_subpolicy(envs, 1024, 0, init=init, critic_warmup=1024))
    moved = weights(train_subpolicy(envs, 1024, 0, init=init, critic_warmup=512))
    actor = [k for k in untrained if k.startswith(("mlp_extractor.policy_net", "action_net"))]
    critic = [k for k in untrained if k.startswith(("mlp_extractor.value_net", "value_net"))]
    assert actor and critic
    assert all(torch.equal(warmed[k], untrained[k]) for k in actor)  # pi_old's weights, held
    assert not all(torch.equal(warmed[k], untrained[k]) for k in critic)
    assert not all(torch.equal(moved[k], untrained[k]) for k in actor)  # after the warm-up it learns


def test_box_mode_trains_pi_c_with_pi_old_s_ppo_settings_and_corrects_on_box_draws_too(
    failures, cartpole_policy
):
    settings = RefineSettings(subpolicy="box", subpolicy_steps=1024, box_draws=50, box_corrected=40, epochs=2)
    refined = refine_policy(cartpole_policy, [SpecFailures(upright.safety_spec, failures)], settings)
    recorded = dict(cartpole_policy.trained_with)  # train.py's recipe: 32 steps per environment
    rollout = recorded.pop("n_steps") * SUBPOLICY_ENVS
    assert refined.subpolicy_ppo == {"rollout": rollout, "critic_warmup": rollout, **recorded}
    # at most 3 rollouts start in each failure's window: the rest started at box draws
    assert refined.corrected_trajectories > 3 * len(failures)
    windows = refine_policy(
        cartpole_policy, [SpecFailures(upright.safety_spec, failures)], RefineSettings(subpolicy_steps=1024)
    )
    assert windows.subpolicy_ppo == {} and windows.corrected_trajectories <= 3 * len(failures)
    # box mode's pi_c, trained from pi_old's weights, comes back in pi_old's format as a candidate
    pi_c = refined.subpolicy_policy
    assert pi_c.format == cartpole_policy.format and pi_c.activation == cartpole_policy.activation
    assert [w.shape for w, _ in pi_c.layers] == [w.shape for w, _ in cartpole_policy.layers]
    assert not all(
        np.array_equal(a[0], b[0]) for a, b in zip(pi_c.layers, cartpole_policy.layers, strict=True)
    )
    assert windows.subpolicy_policy is None


def test_refine_policy_corrects_towards_a_given_pi_c_deterministically_and_leaves_it_unchanged(
    failures, cartpole_policy
):
    starts = [Start(upright.safety_spec, c.trajectory, c.saddle_step) for c in failures]
    envs = [StartsBeforeSaddle(starts, beta=1.0, window=5) for _ in range(SUBPOLICY_ENVS)]
    init = to_network(cartpole_policy, envs[0].action_space)
    pi_c, other = (train_subpolicy(envs, 1024, seed, init=init) for seed in (0, 1))
    held = {k: v.clone() for k, v in pi_c.policy.state_dict().items()}
    groups = [SpecFailures(upright.safety_spec, failures)]
    settings = RefineSettings(subpolicy="box", box_draws=10, box_corrected=20, epochs=2)
    first, again, towards_other = (
        refine_policy(cartpole_policy, groups, settings, subpolicy=model) for model in (pi_c, pi_c, other)
    )
    assert first.subpolicy_steps == pi_c.num_timesteps == 1024 and first.corrected_trajectories
    assert all(torch.equal(v, held[k]) for k, v in pi_c.policy.state_dict().items())

    def same(a, b):
        return all(
            np.array_equal(x, y)
            for p, q in zip(a.layers, b.layers, strict=True)
            for x, y in zip(p, q, strict=True)
        )

    assert same(first.policy, again.policy)
    assert not same(first.policy, cartpole_policy) and not same(first.policy, towards_other.policy)


def test_box_mode_keeps_pi_c_s_least_failing_checkpoint_and_taking_them_changes_no_training(
    failures, cartpole_policy
):
    starts = [Start(upright.safety_spec, c.trajectory, c.saddle_step) for c in failures]
    envs = [StartsBeforeSaddle(starts, beta=1.0, window=5) for _ in range(SUBPOLICY_ENVS)]
    init = to_network(cartpole_policy, envs[0].action_space)
    snapshots = []
    taken = train_subpolicy(envs, 1024, 0, init=init, rollout=256, critic_warmup=256, snapshots=snapshots)
    plain = train_subpolicy(envs, 1024, 0, init=init, rollout=256, critic_warmup=256)
    final = taken.policy.state_dict()
    assert all(torch.equal(v, plain.policy.state_dict()[k]) for k, v in final.items())
    # one after each actor update but the last: none during the warm-up, each its own weights
    assert [steps for steps, _ in snapshots] == [512, 768]
    assert not any(all(torch.equal(v, state[k]) for k, v in final.items()) for _, state in snapshots)

    groups = [SpecFailures(upright.safety_spec, failures)]
    box = {"subpolicy": "box", "subpolicy_steps": 1024, "box_draws": 50, "box_corrected": 40, "epochs": 2}
    judged_run = refine_policy(cartpole_policy, groups, RefineSettings(**box, subpolicy_checkpoints=3))
    last_run = refine_policy(cartpole_policy, groups, RefineSettings(**box))
    judged = judged_run.subpolicy_checkpoints
    assert [f["steps"] for f in judged] == [512, 768, 1024] and last_run.subpolicy_checkpoints == []
    assert all(f["judged"] == judged[0]["judged"] > len(failures) for f in judged)  # failures and box draws
    keeping = [f for f in judged if f["keeps_reward"]]
    (kept,) = [f for f in judged if f["kept"]]
    assert kept is min(keeping, key=lambda f: (f["failing"], f["steps"]))
    # pi_c is the kept checkpoint: the last one, as without judging, only if that one is kept
    same = all(
        np.array_equal(a[0], b[0])
        for a, b in zip(judged_run.subpolicy_policy.layers, last_run.subpolicy_policy.layers, strict=True)
    )
    assert same == (kept is judged[-1])


@safety_spec(
    env="CartPole-v1",
    bounds={
        "push": piecewise_constant((-9.0, 9.0), segments=5),
        "observation_offset": [
            (-0.02, 0.02),
            (-0.01, 0.01),
            interpolated((-0.05, 0.05), control_points=3),
            (-0.01, 0.01),
        ],
    },
    horizon=200,
    budget=24,
    shrink_budget=0,
)
def pushed(trajectory):
    return 0.2 - np.abs(trajectory.signal("theta")).max()


def test_sub_policy_episodes_replay_and_continue_under_the_failure_s_own_disturbances(cartpole_policy):
    """A failure under pushes and observation offsets is replayed with them (without them the
    replay leaves the record at the first push), pi_c's episode goes on under the same schedule,
    and pi_c sees what the policy saw: the true observation plus the offset."""
    spec = pushed.safety_spec
    result = find_counterexamples(spec, cartpole_policy, seed=0)
    failure = next(c for c in result.counterexamples if c.saddle_step and c.saddle_step > 3)
    record = failure.trajectory
    assert np.abs(record.disturbances["push"]).max() > 0
    env = StartsBeforeSaddle([Start(spec, record, failure.saddle_step)], beta=1.0, window=5)
    start = failure.saddle_step - 3
    seen = [env.begin(env.starts[0], start)]
    for action in record.actions[start:]:
        seen.append(env.step(action)[0])
    episode = env.episode()
    assert np.array_equal(episode.observations, record.observations)
    assert set(episode.disturbances) == set(record.disturbances)
    for label, values in record.disturbances.items():
        assert np.array_equal(episode.disturbances[label], values)
    offsets = np.stack([record.disturbances[f"observation_offset[{i}]"] for i in range(4)], axis=1).astype(
        np.float32
    )
    expected = record.observations[start:-1] + offsets[start:]
    assert np.array_equal(np.stack(seen[:-1]), expected)
    # the nominal rollouts (reward, retention states) run the spec without disturbances
    states, reward = nominal_states_and_reward(spec, cartpole_policy, 2, 0)
    assert reward == 200.0 and states.shape == (400, 4)


def test_the_correction_stops_at_the_first_epoch_after_which_its_failures_pass(cartpole_policy):
    network = to_network(cartpole_policy, gym.spaces.Discrete(2))
    rng = np.random.default_rng(0)
    states = rng.uniform(-0.05, 0.05, (512, 4)).astype(np.float32)
    data = CorrectionData(states, np.ones(512, dtype=np.int64), np.full(512, np.log(0.9), dtype=np.float32))
    asked = []

    def failing(candidate):
        asked.append(candidate.act(states[:1]).copy())
        return 3 - len(asked)  # 2, 1, 0

    figures = correct(network, data, states, epochs=30, failing=failing)
    assert figures["epochs"] == 3 and len(asked) == 3 and figures["failing"] == [2, 1, 0]
    assert not np.array_equal(asked[0], asked[1])  # each pass moved pi_theta before it was asked
    assert correct(to_network(cartpole_policy, gym.spaces.Discrete(2)), data, states, epochs=3)["epochs"] == 3


def test_a_correction_whose_failures_never_all_pass_keeps_its_best_epoch_and_gives_up(cartpole_policy):
    rng = np.random.default_rng(0)
    states = rng.uniform(-0.05, 0.05, (512, 4)).astype(np.float32)
    data = CorrectionData(states, np.ones(512, dtype=np.int64), np.full(512, np.log(0.9), dtype=np.float32))
    counts, weights = iter([4, 2, 3, 2, 5, 2, 2, 9, 9]), []

    def failing(candidate):
        weights.append(copy.deepcopy(candidate.state_dict()))
        return next(counts)

    network = to_network(cartpole_policy, gym.spaces.Discrete(2))
    figures = correct(network, data, states, epochs=30, failing=failing, patience=5)
    # the lowest count (2) first at pass 2; five passes without a lower one: stop after pass 7
    assert (
        figures["epochs"] == 7 and figures["best_epoch"] == 2 and figures["failing"] == [4, 2, 3, 2, 5, 2, 2]
    )
    kept = network.state_dict()
    assert all(torch.equal(kept[k], weights[1][k]) for k in kept)  # pass 2's weights, not the last
    assert not all(torch.equal(kept[k], weights[-1][k]) for k in kept)


def test_the_reward_line_is_the_kept_share_of_pi_old_s_reward_whatever_its_sign():
    before = {"up": {"nominal_reward": 500.0}, "down": {"nominal_reward": -100.0}}
    assert reward_shortfall({"up": 475.0, "down": -105.0}, before, 0.95, "its") == ""  # on the line
    assert reward_shortfall({"up": 474.9}, before, 0.95, "its") == (
        "its nominal reward 474.9 on up is under 475 (95% of pi_old's 500)"
    )
    assert reward_shortfall({"down": -105.1}, before, 0.95, "pi_c's") == (
        "pi_c's nominal reward -105.1 on down is under -105 (pi_old's -100 less 5% of its magnitude)"
    )
    # the share as given, not rounded to a whole percent
    assert "(95.4% of pi_old's 500)" in reward_shortfall({"up": 476.0}, before, 0.954, "its")
    assert reward_shortfall({"up": 499.0}, before, 1.0, "its") != ""  # 1: none may be lost
    assert reward_shortfall({"up": -1e9, "down": -1e9}, before, 0.0, "its") == ""  # 0: no line


def test_variation_distance_is_equation_6():
    a = np.zeros((3, 2))
    b = np.array([[0.0, 0.0], [3.0, 4.0]])  # shorter: its last state is repeated
    assert trajectory_distance(a, b) == pytest.approx(np.sqrt(25 + 25))
    assert variation_distance([(a, a), (a, b)]) == pytest.approx(np.sqrt(50) / 2)


def test_network_roundtrip_keeps_actions_and_saving_never_touches_the_input(
    cartpole_policy, cartpole_policy_path, tmp_path
):
    env = gym.make("CartPole-v1")
    network = to_network(cartpole_policy, env.action_space)
    observations = np.random.default_rng(0).uniform(-1, 1, size=(200, 4)).astype(np.float32)
    np.testing.assert_allclose(network.act(observations), cartpole_policy.forward(observations), atol=1e-5)
    with torch.no_grad():
        network.body[-1].bias += torch.tensor([100.0, -100.0])  # now always pushes left
    digest = hashlib.sha256(cartpole_policy_path.read_bytes()).hexdigest()
    out = save(export(network, cartpole_policy), cartpole_policy_path, tmp_path / "refined.zip")
    assert hashlib.sha256(cartpole_policy_path.read_bytes()).hexdigest() == digest
    np.testing.assert_allclose(load_policy(out).forward(observations), network.act(observations), atol=1e-5)
    reloaded = load_policy(out).bind(env.observation_space, env.action_space)
    assert {reloaded(o) for o in observations} == {0}
    from stable_baselines3 import PPO

    assert PPO.load(out, device="cpu").predict(observations[0], deterministic=True)[0] == 0
    with pytest.raises(ValueError, match="overwrite"):
        save(export(network, cartpole_policy), cartpole_policy_path, cartpole_policy_path)


@pytest.mark.parametrize("mode", [0o644, 0o640])
def test_the_saved_policy_keeps_the_input_s_permission_bits(
    cartpole_policy, cartpole_policy_path, tmp_path, mode
):
    policy = tmp_path / "in.zip"
    policy.write_bytes(cartpole_policy_path.read_bytes())
    policy.chmod(mode)
    network = to_network(cartpole_policy, gym.make("CartPole-v1").action_space)
    out = save(export(network, cartpole_policy), policy, tmp_path / "in.refined.zip")
    assert stat.S_IMODE(out.stat().st_mode) == mode


@pytest.mark.filterwarnings("ignore:`torch.jit:DeprecationWarning")
def test_torchscript_policy_is_saved_back_as_torchscript(cartpole_policy, tmp_path):
    env = gym.make("CartPole-v1")
    module = to_network(cartpole_policy, env.action_space).body
    path = tmp_path / "policy.pt"
    torch.jit.trace(module, torch.zeros(1, 4)).save(str(path))
    scripted = load_policy(path, trust=True)
    network = to_network(scripted, env.action_space)
    out = save(export(network, scripted), path, tmp_path / "policy.refined.pt")
    again = load_policy(out, trust=True)
    assert again.format == "torchscript"
    observations = np.random.default_rng(1).uniform(-1, 1, size=(50, 4)).astype(np.float32)
    np.testing.assert_allclose(again.forward(observations), scripted.forward(observations), atol=1e-6)


REFINE_SPEC = """
import numpy as np
from pytest_policysafety import safety_spec

@safety_spec(env="CartPole-v1", bounds={"masspole": (0.05, 0.25), "length": (0.4, 0.75),
             "force_mag": (7.0, 12.0), "state": [(-0.05, 0.05)] * 4}, budget=40, shrink_budget=5)
def test_heavy_pole(trajectory):
    return 0.2 - np.abs(trajectory.signal("theta")).max()
"""


@pytest.fixture
def heavy_pole_project(pytester, cartpole_policy_path):
    """The shipped CartPole policy copied into the pytester project as cartpole.zip (returned),
    and ``REFINE_SPEC`` as its test file."""
    policy = pytester.path / "cartpole.zip"
    policy.write_bytes(cartpole_policy_path.read_bytes())
    pytester.makepyfile(test_lander=REFINE_SPEC)
    return policy


def test_refine_removes_a_real_failure_and_the_refined_policy_fails_less_on_its_own(
    pytester, heavy_pole_project
):
    policy = heavy_pole_project
    digest = hashlib.sha256(policy.read_bytes()).hexdigest()
    # the default --refine-steps: with 8,000, pi_c finds a safe continuation for 8 of the 12
    # failures and the correction (which moves pi_old little) leaves one of the others failing
    result = pytester.runpytest(f"--policy={policy}", "--refine", "--safety-report=r.json")
    result.stdout.fnmatch_lines(
        [
            "*policysafety refinement*",
            "*the refined policy passes every spec: each of its * known failures replayed, and 2 fresh "
            "searches per spec*",
            "*spec*known failures*fresh searches*modes*reward*D_v*",
            "*test_heavy_pole* -> 0 of *  0, 0  * -> 0, 0 *",
            # how many iterations it takes depends on how hard the re-check's BO search looks
            "*refined policy (iteration * of *) written to*cartpole.refined.zip",
        ]
    )
    assert result.ret == pytest.ExitCode.OK  # the final policy's result
    assert hashlib.sha256(policy.read_bytes()).hexdigest() == digest
    section = json.loads((pytester.path / "r.json").read_text())["refinement"]
    spec = section["specs"][0]
    before, after = spec["before"], spec["after"]
    assert before["known_failures"] > 0 and after["known_failures"] == 0
    # every failure of pi_old, and of the earlier rounds' searches, was replayed on pi_new
    assert after["known_replayed"] >= before["known_failures"]
    searches = after["fresh_searches"]
    assert [f["failing_evaluations"] for f in searches] == [0, 0]
    seeds = [f["seed"] for f in searches]  # fresh falsifier seeds, distinct, none the first run's
    assert len(set(seeds)) == 2 and before["seed"] not in seeds
    assert after["nominal_reward"] >= 0.95 * before["nominal_reward"]
    best = section["iterations"][section["best_iteration"] - 1]
    assert best["passed"] and all(not r["passed"] for r in section["iterations"][:-1])

    # The refined policy loads back with --policy, and a fresh search of it with yet another seed
    # finds fewer failing rollouts than the same search of the original policy. Not none: one
    # clean re-check search is no proof, and this seed's search (which leaves a found failure
    # mode for the rest of the box) finds a corner of the box the refinement's re-check missed.
    def failing(policy_path, report):
        pytester.runpytest(
            f"--policy={policy_path}", "--safety-seed=77", "--safety-store=none", f"--safety-report={report}"
        )
        return json.loads((pytester.path / report).read_text())["specs"][0]["failing_evaluations"]

    assert failing(section["output"], "again.json") < failing(policy, "old.json")


def test_a_refinement_that_changes_nothing_writes_nothing_says_why_and_exits_1(pytester, heavy_pole_project):
    policy = heavy_pole_project
    # one PPO update of the sub-policy finds no safe continuation: no corrected trajectory
    result = pytester.runpytest(
        f"--policy={policy}",
        "--refine",
        "--refine-steps=1",
        "--refine-iterations=5",
        "--refine-window=7",
        "--safety-report=r.json",
    )
    result.stdout.fnmatch_lines(
        [
            "*refinement changed nothing in 5 rounds, so no policy was written: no corrected trajectory: "
            "pi_c found no safe continuation from the 7 states before the saddle step of any of the * failures*",
        ]
    )
    result.stdout.no_fnmatch_line("*written to*")
    result.stdout.no_fnmatch_line("*known failures*->*")  # no before -> after of an unchanged policy
    assert result.ret == pytest.ExitCode.TESTS_FAILED
    assert sorted(p.name for p in pytester.path.glob("*.zip")) == ["cartpole.zip"]
    section = json.loads((pytester.path / "r.json").read_text())["refinement"]
    assert section["output"] is None and not section["passed"]
    assert [r["corrected_trajectories"] for r in section["iterations"]] == [0] * 5
    # pi_c's steps double after each round that corrected nothing, up to 8 times --refine-steps
    assert [r["subpolicy_steps"] for r in section["iterations"]] == [1, 2, 4, 8, 8]


def test_a_refinement_no_better_than_its_input_on_the_evidence_writes_nothing_says_so_and_exits_1(
    pytester, heavy_pole_project
):
    policy = heavy_pole_project
    stale = pytester.path / "out" / "best.zip"  # an earlier run's output: left as it was
    stale.parent.mkdir()
    stale.write_bytes(b"an earlier refinement")
    # pi_c finds corrected trajectories, but a correction with this learning rate leaves pi_new
    # at pi_old: every failure known at the end fails on both, so nothing is written
    result = pytester.runpytest(
        f"--policy={policy}",
        "--refine",
        "--refine-steps=8000",
        "--refine-lr=1e-9",
        "--refine-iterations=2",
        "--refine-out=out/best.zip",
        "--safety-batch=2",
        "--safety-store=none",  # no store entry joins the known failures: they are counted below
        "--safety-report=r.json",
    )
    result.stdout.fnmatch_lines(
        [
            "*refinement found no policy better than the input, so none was written (*out/best.zip from "
            "before is left as it was): the best policy (iteration * of 2) fails * of the * failures known "
            "at the end, its fresh searches' * among them, and the input fails * of them; of the input's "
            "own * failing rollouts it still fails *",
            "*test_heavy_pole* -> * of * (pi_old *, 0 new; of pi_old's *, * left)*",
        ]
    )
    result.stdout.no_fnmatch_line("*written to*")
    assert result.ret == pytest.ExitCode.TESTS_FAILED
    assert stale.read_bytes() == b"an earlier refinement" and len(list(stale.parent.iterdir())) == 1
    section = json.loads((pytester.path / "r.json").read_text())["refinement"]
    assert section["output"] is None and not section["passed"]
    spec = section["specs"][0]
    after, rounds = spec["after"], section["iterations"]
    assert len(rounds) == 2 and all(r["corrected_trajectories"] > 0 for r in rounds)
    assert after["known_failures"] > 0 and not after["passed"]
    assert after["known_failures"] >= spec["before"]["known_failures_at_end"]  # not better than pi_old
    # pi_new is pi_old to the last replay: it fails exactly pi_old's, none that pi_old passes
    assert after["known_failures"] == spec["before"]["known_failures_at_end"]
    assert after["known_failures_new"] == 0
    assert after["input_failures_left"] == spec["before"]["known_failures"] > 0  # none of its own repaired
    # both rounds are judged on every failure known at the end: pi_old's and both rounds' searches'
    found = spec["before"]["known_failures"] + sum(r["failing_evaluations"] for r in rounds)
    assert after["known_replayed"] == found
    # round 1's pi_new is scored at its round's end on its own search's finds too (it fails
    # each again: rollouts are deterministic), the score the next round's input is chosen by;
    # round 2 replays them from the start
    first = next(iter(rounds[0]["specs"].values()))
    assert (
        rounds[0]["known_failures_at_round_end"] == first["known_failures"] + first["fresh_failures_distinct"]
    )
    assert next(iter(rounds[1]["specs"].values()))["known_replayed"] == (
        first["known_replayed"] + first["fresh_failures_distinct"]
    )
    result.stdout.fnmatch_lines(
        [
            "policysafety refinement: round 1 of 2: round 2 refines round 1's pi_new: it fails "
            f"{rounds[0]['known_failures_at_round_end']} of * failures known at the round's end (* s)"
        ]
    )
    # round 1 met round 2's findings only at the end, so it fails at least what it failed then
    assert (
        rounds[0]["known_failures_at_end"] >= rounds[0]["known_failures"] + rounds[0]["failing_evaluations"]
    )
    assert after["known_failures"] == rounds[section["best_iteration"] - 1]["known_failures_at_end"]
    assert after["known_failures"] == min(r["known_failures_at_end"] for r in rounds)
    # pi_old replayed on the same set: it fails at least its own failures
    assert spec["before"]["known_failures"] <= spec["before"]["known_failures_at_end"] <= found
    # the re-checks search with the first run's batch
    assert [s["batch"] for s in after["fresh_searches"]] == [2, 2]


#: One round with 8,000 pi_c steps, which repairs most of the heavy-pole spec's failures and not
#: all of them: its best goes to out/best.zip, the report to r.json.
ONE_ROUND_TO_BEST = (
    "--refine",
    "--refine-steps=8000",
    "--refine-iterations=1",
    "--refine-out=out/best.zip",
    "--safety-report=r.json",
)


def test_a_refinement_better_than_its_input_that_does_not_pass_writes_its_best_and_exits_1(
    pytester, heavy_pole_project
):
    policy = heavy_pole_project
    policy.chmod(0o644)
    result = pytester.runpytest(f"--policy={policy}", *ONE_ROUND_TO_BEST)
    result.stdout.fnmatch_lines(
        [
            "*refinement could not remove every failure: the best policy (iteration 1 of 1) still fails * "
            "of the * failures known at the end, its fresh searches' * among them (the input fails * of "
            "them); of the input's own * failing rollouts and the store's * it still fails *",
            "*test_heavy_pole* -> * of * (pi_old *, * new; of pi_old's *, * left; of the store's *, * left)*",
            "*written to*out/best.zip",
            "* failures that *out/best.zip still fails were added to the counterexample store "
            "(.policysafety/test_lander/test_heavy_pole.json): pytest --policy=*out/best.zip replays them first",
        ]
    )
    assert result.ret == pytest.ExitCode.TESTS_FAILED
    out = pytester.path / "out" / "best.zip"
    assert load_policy(out).format == "sb3"
    assert stat.S_IMODE(out.stat().st_mode) == 0o644  # the input's, not mkstemp's 0600
    section = json.loads((pytester.path / "r.json").read_text())["refinement"]
    spec = section["specs"][0]
    assert section["output"] == str(out) and not section["passed"]
    assert 0 < spec["after"]["known_failures"] < spec["before"]["known_failures_at_end"]
    # pi_old's run stored its mode's shrunk counterexample, a point its search did not evaluate:
    # the refinement knew it from the start, beside pi_old's own, and counts it apart
    before, after = spec["before"], spec["after"]
    assert before["stored_known"] >= 1 and after["stored_failures_left"] <= before["stored_known"]
    assert after["input_failures_left"] + after["stored_failures_left"] <= after["known_failures"]
    left = after["input_failures_left"] + after["stored_failures_left"]
    assert result.stdout.str().count(f"and the store's {before['stored_known']} ") == 1
    assert f"it still fails {left}\n" in result.stdout.str()
    # the store holds what the written policy still fails, so a later run of it fails on them
    # first instead of passing where --refine said it fails (a search with the spec's seed may
    # well find nothing on it)
    entries = json.loads((pytester.path / ".policysafety/test_lander/test_heavy_pole.json").read_text())
    left = [e for e in entries["counterexamples"] if e["kind"] == "refinement"]
    assert section["stored"]["added"] == len(left) > 0
    assert {e["policy"]["file"] for e in left} == {"best.zip"}
    assert all(e["found_by"] == {"search": "refinement", "seed": 0} for e in left)
    assert all(min(e["robustness"].values()) < 0 and e["saddle_step"] is not None for e in left)
    again = pytester.runpytest("--policy=out/best.zip", "--safety-report=again.json")
    assert again.ret == pytest.ExitCode.TESTS_FAILED
    record = json.loads((pytester.path / "again.json").read_text())["specs"][0]
    assert record["evaluations"] == record["store"]["replayed"]  # the replay's verdict: no search ran
    # every stored entry is among the failures known at the end: the replay fails exactly those
    assert record["store"]["still_failing"] == spec["after"]["known_failures"]
    assert record["store"]["added"] == 0  # a replay that finds them again adds nothing


ALWAYS_FAILING_SPEC = """

@safety_spec(env="CartPole-v1", bounds={"masspole": (0.05, 0.25)}, budget=6, shrink_budget=0)
def test_always_tilted(trajectory):
    return -1.0 - 0.0 * np.abs(trajectory.signal("theta")).max()
"""


def test_a_store_file_that_cannot_be_written_is_named_and_the_other_specs_failures_are_still_added(
    pytester, heavy_pole_project
):
    # a second spec that every policy fails (so the written policy leaves failures of both), and
    # a conftest that turns the heavy-pole spec's store file into a directory just before the
    # refinement adds to it: a real OSError from the filesystem, hit in the last step
    policy = heavy_pole_project
    pytester.makepyfile(test_lander=REFINE_SPEC + ALWAYS_FAILING_SPEC)
    pytester.makeconftest(
        """
import pytest_policysafety.refine.session as session

real = session.store_left


def sabotaged(store, *args, **kwargs):
    if store.path.name == "test_heavy_pole.json":
        store.path.unlink()
        store.path.mkdir()
    return real(store, *args, **kwargs)


session.store_left = sabotaged


def pytest_unconfigure(config):  # the run is in this process: leave the module as it was
    session.store_left = real
"""
    )
    result = pytester.runpytest(f"--policy={policy}", *ONE_ROUND_TO_BEST)
    result.stdout.fnmatch_lines(
        [
            "*written to*out/best.zip",
            "the failures *out/best.zip still fails were not all added to the counterexample store: "
            ".policysafety/test_lander/test_heavy_pole.json: Is a directory",
            "* failures that *out/best.zip still fails were added to the counterexample store "
            "(.policysafety/test_lander/test_always_tilted.json): pytest --policy=*out/best.zip replays them first",
        ]
    )
    assert "Traceback" not in result.stdout.str() and "INTERNALERROR" not in result.stdout.str()
    assert result.ret == pytest.ExitCode.TESTS_FAILED
    section = json.loads((pytester.path / "r.json").read_text())["refinement"]
    assert section["output"] == str(pytester.path / "out" / "best.zip")
    assert load_policy(pytester.path / "out" / "best.zip").format == "sb3"  # the policy stays written
    assert "test_heavy_pole.json" in section["store_error"]
    assert section["stored"]["files"] == [".policysafety/test_lander/test_always_tilted.json"]
    entries = json.loads((pytester.path / ".policysafety/test_lander/test_always_tilted.json").read_text())
    left = [e for e in entries["counterexamples"] if e["kind"] == "refinement"]
    assert section["stored"]["added"] == len(left) > 0
    (tilted,) = [s for s in section["specs"] if s["nodeid"].endswith("test_always_tilted")]
    # every failure of the always-failing spec known at the end (the store's entries of pi_old's
    # run among them) fails the written policy too, and the file now holds each of them once
    assert len(entries["counterexamples"]) == tilted["after"]["known_failures"]


def test_refine_seed_draws_another_refinement_and_is_recorded(pytester, heavy_pole_project):
    policy = heavy_pole_project
    rounds, before = {}, {}
    for seed in (0, 1):
        result = pytester.runpytest(
            f"--policy={policy}",
            "--refine",
            "--refine-steps=8000",
            "--refine-iterations=1",
            "--refine-checks=1",
            f"--refine-seed={seed}",
            f"--refine-out=out/seed{seed}.zip",
            "--safety-store=none",
            f"--safety-report=r{seed}.json",
        )
        section = json.loads((pytester.path / f"r{seed}.json").read_text())["refinement"]
        assert section["settings"]["seed"] == seed
        (rounds[seed],) = section["iterations"]
        before[seed] = [spec["before"]["known_failures"] for spec in section["specs"]]
        assert rounds[seed]["corrected_trajectories"] > 0, result.stdout.str()
    # the searches keep their seeds: the same failures to refine on; pi_c and the correction drew otherwise
    assert before[0] == before[1] and before[0][0] > 0
    assert rounds[0]["corrected_states"] != rounds[1]["corrected_states"]
    assert rounds[0]["specs"] != rounds[1]["specs"]


def test_refine_tries_draws_more_refinements_per_round_each_judged_on_the_same_evidence(
    pytester, heavy_pole_project
):
    policy = heavy_pole_project
    common = [
        "--refine",
        "--refine-steps=8000",
        "--refine-iterations=1",
        "--refine-checks=1",
        "--safety-store=none",
    ]
    result = pytester.runpytest(f"--policy={policy}", *common, "--refine-tries=2", "--safety-report=r.json")
    section = json.loads((pytester.path / "r.json").read_text())["refinement"]
    assert section["settings"]["tries"] == 2
    (round_1,) = section["iterations"]
    (second,) = round_1["tries"]  # the round's record is its first try's
    assert second["try"] == 2 and second["iteration"] == 1 and second["refined_from"] is None
    assert round_1["round_wall_s"] == round_1["wall_s"] + second["wall_s"]
    # both tries are judged on the same search seed, and the second replays every failure known
    # as its check begins: the first try's known failures and what the first try's search found
    first_spec, second_spec = (next(iter(r["specs"].values())) for r in (round_1, second))
    assert first_spec["fresh_failures_distinct"] > 0
    assert (
        second_spec["known_replayed"] == first_spec["known_replayed"] + first_spec["fresh_failures_distinct"]
    )
    assert [f["seed"] for f in first_spec["fresh_searches"]] == [
        f["seed"] for f in second_spec["fresh_searches"]
    ]
    assert round_1["corrected_states"] != second["corrected_states"]  # another seed, another refinement
    # the first try does not pass (it fails a known failure, and its search finds one); the
    # second does, which ends the round: its policy is the one passed and written
    assert not round_1["passed"] and second["passed"]
    assert section["passed"] and section["best_try"] == 2 and result.ret == pytest.ExitCode.OK
    assert section["specs"][0]["after"]["known_failures"] == 0
    result.stdout.fnmatch_lines(["*refined policy (iteration 1 of 1, try 2 of 2) written*"])
    # a line as each phase begins or ends, so a CI log is not silent for the refinement's minutes
    phases = "policysafety refinement: round 1 of 1, try"
    found = first_spec["fresh_searches"][0]["failing_evaluations"]  # 1 on one processor type, 3 on another
    result.stdout.fnmatch_lines(
        [
            f"{phases} 1 of 2: refining pi_old on * failing rollouts (pi_c: 8000 steps) (* s)",
            f"{phases} 1 of 2: re-checking pi_new: * known failures replayed, 1 fresh search per spec (* s)",
            f"{phases} 1 of 2: pi_new does not pass: it fails {first_spec['known_failures']} of * known "
            f"failures, and its fresh search found {found} failing rollout{'' if found == 1 else 's'} (* s)",
            f"{phases} 2 of 2: refining pi_old on *",
            f"{phases} 2 of 2: pi_new passes: it passes all * known failures, and its fresh search found no "
            "failing rollouts (* s)",
        ]
    )

    # the second try is the one-try refinement with its seed: round 1 of --refine-seed 1000000
    quiet = pytester.runpytest(
        "-q", f"--policy={policy}", *common, "--refine-seed=1000000", "--safety-report=s.json"
    )
    assert "policysafety refinement: round" not in quiet.stdout.str()  # -q: no phase lines
    (alone,) = json.loads((pytester.path / "s.json").read_text())["refinement"]["iterations"]
    assert alone["corrected_states"] == second["corrected_states"]
    assert alone["known_failures"] == second["known_failures"]
    assert next(iter(alone["specs"].values()))["fresh_searches"] == second_spec["fresh_searches"]


def test_a_refined_policy_that_loses_reward_does_not_pass_and_is_not_written_unless_the_line_allows_it(
    pytester, heavy_pole_project
):
    policy = heavy_pole_project
    # a correction with this learning rate removes every failure and loses a sixth of the reward
    args = [
        f"--policy={policy}",
        "--refine",
        "--refine-steps=8000",
        "--refine-lr=0.1",
        "--refine-iterations=1",
        "--safety-store=none",
    ]
    result = pytester.runpytest(*args, "--safety-report=r.json")
    result.stdout.fnmatch_lines(
        [
            "policysafety refinement: round 1 of 1: pi_new does not pass: it fails 0 of * known failures, and "
            "its fresh searches found no failing rollouts; its nominal reward * is under 475 *",
            "policysafety refinement: no round passed: judging the one candidate on every failure known at the end *",
            "*refinement found no policy that keeps 95% of the input's nominal reward (--refine-reward-kept), "
            "so none was written: the best policy (iteration 1 of 1) fails 0 of the * failures known at the "
            "end (the input fails * of them); of the input's own * failing rollouts it still fails 0, and "
            "its nominal reward * on test_lander.py::test_heavy_pole "
            "is under 475 (95% of pi_old's 500)",
        ]
    )
    result.stdout.no_fnmatch_line("*written to*")
    assert result.ret == pytest.ExitCode.TESTS_FAILED
    assert sorted(p.name for p in pytester.path.glob("*.zip")) == ["cartpole.zip"]
    section = json.loads((pytester.path / "r.json").read_text())["refinement"]
    spec = section["specs"][0]
    after, round_1 = spec["after"], section["iterations"][0]
    # safe on every piece of evidence: only the reward stops it
    assert after["known_failures"] == 0 and [f["failing_evaluations"] for f in after["fresh_searches"]] == [
        0,
        0,
    ]
    reward = after["nominal_reward"]
    assert reward < 0.95 * spec["before"]["nominal_reward"]
    assert not after["keeps_reward"] and not after["passed"] and not round_1["passed"]
    assert section["output"] is None and "(95% of pi_old's 500)" in round_1["reward_lost"]

    # the same refinement, with a line under its reward: it passes and is written
    line = reward / spec["before"]["nominal_reward"] - 0.01
    result = pytester.runpytest(*args, f"--refine-reward-kept={line}", "--safety-report=again.json")
    assert result.ret == pytest.ExitCode.OK
    section = json.loads((pytester.path / "again.json").read_text())["refinement"]
    assert section["passed"] and section["specs"][0]["after"]["nominal_reward"] == reward
    assert load_policy(section["output"]).format == "sb3"


def test_a_round_whose_candidates_all_lost_the_reward_is_followed_by_refining_its_input_again(
    pytester, heavy_pole_project
):
    policy = heavy_pole_project
    # as above: round 1's pi_new removes every failure and loses a sixth of the reward
    result = pytester.runpytest(
        f"--policy={policy}",
        "--refine",
        "--refine-steps=8000",
        "--refine-lr=0.1",
        "--refine-iterations=2",
        "--safety-store=none",
        "--safety-report=r.json",
    )
    section = json.loads((pytester.path / "r.json").read_text())["refinement"]
    round_1, round_2 = section["iterations"]
    assert round_1["refined_from"] is None  # pi_old itself
    assert round_1["known_failures"] == 0 and round_1["reward_lost"] and not round_1["passed"]
    # round 2 refines pi_old again, with its own seed: another pi_c, another correction
    assert round_2["refined_from"] is None
    result.stdout.fnmatch_lines(
        [
            "policysafety refinement: round 1 of 2: round 2 refines pi_old again: no candidate of this "
            "round keeps the reward (* s)"
        ]
    )
    # round 1 corrected something (else round 2's pi_c would train for twice the steps)
    assert round_2["subpolicy_steps"] == round_1["subpolicy_steps"]
    rewards = [next(iter(r["specs"].values()))["nominal_reward"] for r in (round_1, round_2)]
    assert rewards[0] != rewards[1] and max(rewards) < 475
    assert section["output"] is None
    assert result.ret == pytest.ExitCode.TESTS_FAILED
    assert sorted(p.name for p in pytester.path.glob("*.zip")) == ["cartpole.zip"]


TRACK_SPEC = """
import numpy as np
from pytest_policysafety import safety_spec

@safety_spec(env="CartPole-v1", bounds={"state": [(-0.05, 0.05)] * 4}, budget=5, shrink_budget=0)
def test_stays_on_the_track(trajectory):
    x = trajectory.signal("x")
    return min(1.0 - np.abs(x).max(), len(x) - 500.0)
"""


def test_a_refined_policy_that_fails_fewer_in_all_but_more_of_one_spec_than_the_input_is_not_written(
    pytester, heavy_pole_project
):
    policy = heavy_pole_project
    pytester.makepyfile(test_track=TRACK_SPEC)  # pi_old passes it; the refined policy does not
    result = pytester.runpytest(
        f"--policy={policy}",
        "--refine",
        "--refine-steps=8000",
        "--refine-lr=0.1",
        "--refine-iterations=1",
        "--refine-reward-kept=0",  # the reward line off: the per-spec rule alone decides
        "--safety-store=none",
        "--safety-report=r.json",
    )
    result.stdout.fnmatch_lines(
        [
            # with several specs the phase line's verdict gives each spec's counts
            "policysafety refinement: round 1 of 1: pi_new does not pass: it fails * of * known failures, "
            "and its fresh searches found * failing rollout* (test_heavy_pole: 0 of * known, * fresh; "
            "test_stays_on_the_track: * of * known, * fresh) (* s)",
            "*refinement found no policy better than the input, so none was written: the best policy "
            "(iteration 1 of 1) fails * of the * failures known at the end, its fresh searches' * among "
            "them, and the input fails * of them; it fails more of them than the input on "
            "test_track.py::test_stays_on_the_track; of the input's own * failing rollouts it still fails *",
            "*test_heavy_pole* -> 0 of * (pi_old *, 0 new; of pi_old's *, 0 left)*",
            "*test_stays_on_the_track*0 -> * of * (pi_old 0, * new; of pi_old's 0, 0 left)*",
        ]
    )
    assert result.ret == pytest.ExitCode.TESTS_FAILED
    assert "the store's" not in result.stdout.str()  # --safety-store none: no entry known before
    assert sorted(p.name for p in pytester.path.glob("*.zip")) == ["cartpole.zip"]
    section = json.loads((pytester.path / "r.json").read_text())["refinement"]
    assert section["output"] is None
    pole, track = ({"before": s["before"], "after": s["after"]} for s in section["specs"])
    # fewer failing in all than pi_old: only the track spec, which the refinement broke, stops it
    total = sum(s["after"]["known_failures"] for s in (pole, track))
    assert total < sum(s["before"]["known_failures_at_end"] for s in (pole, track))
    assert pole["after"]["known_failures"] == 0 and track["before"]["known_failures_at_end"] == 0
    assert pole["after"]["input_failures_left"] == 0 < pole["before"]["known_failures"]
    broken = track["after"]
    assert 0 < broken["known_failures"] == broken["known_failures_new"] == broken["known_replayed"]
    # each failure its own searches found is a distinct known failure it fails; the searches
    # (their first points are the box's corners) count some points twice
    assert broken["fresh_failures_distinct"] == broken["known_failures"] < broken["failing_evaluations"]


def test_box_mode_checks_pi_c_itself_when_pi_new_fails_also_on_pi_new_s_finds(pytester, heavy_pole_project):
    policy = heavy_pole_project
    # a correction with this learning rate leaves pi_new at pi_old, so pi_new fails its re-check
    result = pytester.runpytest(
        f"--policy={policy}",
        "--refine",
        "--refine-subpolicy=box",
        "--refine-lr=1e-9",
        "--refine-iterations=1",
        "--safety-store=none",
        "--safety-report=r.json",
    )
    section = json.loads((pytester.path / "r.json").read_text())["refinement"]
    round_1 = section["iterations"][0]
    assert not round_1["passed"] and round_1["known_failures"] > 0
    # pi_c is checked with pi_new's search seeds, on pi_new's known failures and on what pi_new's
    # searches found
    pi_c, pi_new = round_1["pi_c"], next(iter(round_1["specs"].values()))
    spec = next(iter(pi_c["specs"].values()))
    assert pi_new["fresh_failures_distinct"] > 0
    assert spec["known_replayed"] == pi_new["known_replayed"] + pi_new["fresh_failures_distinct"]
    assert [f["seed"] for f in spec["fresh_searches"]] == [f["seed"] for f in pi_new["fresh_searches"]]
    assert pi_c["known_failures"] < round_1["known_failures"]  # pi_c learnt over the box
    assert section["best_candidate"] == "pi_c"
    result.stdout.fnmatch_lines(
        ["*refined policy (iteration 1 of 1, pi_c itself: the sub-policy trained over the box) written to*"]
    )
    assert (result.ret == pytest.ExitCode.OK) == pi_c["passed"] == section["passed"]
    written = load_policy(section["output"])
    assert written.format == "sb3"
    assert not all(
        np.array_equal(a[0], b[0]) for a, b in zip(written.layers, load_policy(policy).layers, strict=True)
    )


#: One box-mode round judging 3 of pi_c's checkpoints, its report in r.json.
CHECKPOINTS_RUN = (
    "--refine",
    "--refine-subpolicy=box",
    "--refine-steps=2048",
    "--refine-checkpoints=3",
    "--refine-iterations=1",
    "--refine-checks=1",
    "--safety-store=none",
    "--safety-report=r.json",
)


def test_refine_checkpoints_judges_pi_c_s_checkpoints_and_reports_each(pytester, heavy_pole_project):
    result = pytester.runpytest(f"--policy={heavy_pole_project}", *CHECKPOINTS_RUN)
    assert result.ret in (pytest.ExitCode.OK, pytest.ExitCode.TESTS_FAILED)
    section = json.loads((pytester.path / "r.json").read_text())["refinement"]
    assert section["settings"]["subpolicy_checkpoints"] == 3
    judged = section["iterations"][0]["subpolicy_checkpoints"]
    steps = [c["steps"] for c in judged]
    assert len(judged) == 3 and steps == sorted(steps) and steps[-1] >= 2048
    assert sum(c["kept"] for c in judged) == 1 and all(c["judged"] > 0 for c in judged)
    (kept,) = [c for c in judged if c["kept"]]
    result.stdout.fnmatch_lines(
        [
            f"policysafety refinement: round 1 of 1: pi_c kept at {kept['steps']:,} of {steps[-1]:,} steps: "
            f"it fails {kept['failing']} of the {kept['judged']} failures and box draws it learns from, the "
            "fewest of the * checkpoints judged* (* s)"
        ]
    )


@pytest.mark.filterwarnings("ignore:`torch.jit:DeprecationWarning")
def test_refine_checkpoints_on_a_torchscript_policy_says_they_are_not_used(
    pytester, heavy_pole_project, cartpole_policy
):
    # pi_c starts from pi_old's weights only for an MlpPolicy: from TorchScript it trains from
    # scratch, is no candidate, and has no checkpoints to judge; the user hears so
    module = to_network(cartpole_policy, gym.make("CartPole-v1").action_space).body
    path = pytester.path / "policy.pt"
    torch.jit.trace(module, torch.zeros(1, 4)).save(str(path))
    result = pytester.runpytest(
        f"--policy={path}",
        "--policy-trust",
        *CHECKPOINTS_RUN,
        "-W",
        "ignore:`torch.jit:DeprecationWarning",  # the refined policy is saved as TorchScript
    )
    assert result.ret in (pytest.ExitCode.OK, pytest.ExitCode.TESTS_FAILED)
    unused = (
        "--refine-checkpoints 3 is not used: pi_c's checkpoints are judged only when it starts from "
        f"pi_old's weights (an SB3 PPO or A2C archive); {path} is a TorchScript module, so pi_c "
        "trains from scratch"
    )
    # the phase line as the refinement begins, then the summary's line
    result.stdout.fnmatch_lines(
        [f"policysafety refinement: {unused} (* s)", "*= policysafety refinement =*", unused]
    )
    section = json.loads((pytester.path / "r.json").read_text())["refinement"]
    assert section["checkpoints_unused"] == unused
    (round_1,) = section["iterations"]
    assert "subpolicy_checkpoints" not in round_1 and "pi_c" not in round_1


PUSH_SPEC = """
import numpy as np
from pytest_policysafety import piecewise_constant, safety_spec

@safety_spec(env="CartPole-v1", bounds={"push": piecewise_constant((-9.0, 9.0), segments=5)},
             horizon=200, budget=24, shrink_budget=0)
def test_pushed(trajectory):
    return 0.2 - np.abs(trajectory.signal("theta")).max()
"""


def test_refine_runs_a_spec_with_pushes_end_to_end(pytester, cartpole_policy_path):
    """``--refine`` on a spec whose failures come from pushes during the episode: the failures
    are replayed under their pushes and pi_c trains under them (before, an INTERNALERROR). At the
    default ``--refine-steps``: from the failures the search finds since its believer batches
    (pushes of up to 9 N, saddle steps as early as 53), pi_c found no safe continuation with
    4,000 or 8,000 steps and found some with 12,000."""
    policy = pytester.path / "cartpole.zip"
    policy.write_bytes(cartpole_policy_path.read_bytes())
    pytester.makepyfile(test_pushed=PUSH_SPEC)
    result = pytester.runpytest(
        f"--policy={policy}",
        "--refine",
        "--refine-iterations=1",
        "--refine-checks=1",
        "--safety-store=none",
        "--safety-report=r.json",
    )
    assert "INTERNALERROR" not in result.stdout.str() + result.stderr.str()
    assert result.ret in (pytest.ExitCode.OK, pytest.ExitCode.TESTS_FAILED)
    section = json.loads((pytester.path / "r.json").read_text())["refinement"]
    round_1 = section["iterations"][0]
    assert round_1["corrected_trajectories"] > 0  # pi_c found safe continuations under the pushes
    spec = section["specs"][0]
    assert spec["before"]["known_failures"] > 0
    assert spec["after"]["known_replayed"] >= spec["before"]["known_failures"]
    assert spec["after"]["nominal_reward"] == pytest.approx(200.0)
