import functools
from typing import Any

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from pettingzoo import ParallelEnv
from pettingzoo.test import parallel_api_test
from pettingzoo.utils.conversions import parallel_to_aec
from stable_baselines3.common.logger import configure

from sb3_lazyact import LazyMAPPO
from sb3_lazyact.common.wrappers import composite_action_space
from sb3_lazyact.mappo import evaluate_lazy_mappo
from sb3_lazyact.mappo.policies import LazyMAPPOPolicy, critic_observation_space

GAMMA = 0.9


class TargetMatchEnv(ParallelEnv):
    """
    Three agents observe a one-hot target that changes every 3 steps; an agent earns ``1 + 0.1 * t`` plus its
    index / 10 for picking the target (``0.1 * t`` otherwise). ``die_agent`` terminates at ``die_step``; every
    agent is truncated at ``max_steps``. Rewards and actions are logged for the tests.
    """

    metadata = {"name": "target_match_v0"}

    def __init__(
        self,
        max_steps: int = 10,
        die_agent: str | None = "agent_2",
        die_step: int = 4,
        with_state: bool = False,
        hetero: bool = False,
        with_mask: bool = False,
        mask_in_obs: bool = False,
    ) -> None:
        self.possible_agents = ["agent_0", "agent_1", "agent_2"]
        self.agents: list[str] = []
        self.render_mode = None
        self.max_steps = max_steps
        self.die_agent = die_agent
        self.die_step = die_step
        self.with_state = with_state
        self.hetero = hetero
        self.with_mask = with_mask or mask_in_obs
        self.mask_in_obs = mask_in_obs
        self.t = 0
        self.reward_log: list[dict[str, float]] = []
        self.action_log: list[dict[str, int]] = []

    @functools.cache  # noqa: B019
    def observation_space(self, agent: str) -> spaces.Space:
        box = spaces.Box(0.0, 1.0, shape=(3,), dtype=np.float32)
        if self.mask_in_obs:
            return spaces.Dict({"observation": box, "action_mask": spaces.Box(0, 1, shape=(3,), dtype=np.int8)})
        return box

    @functools.cache  # noqa: B019
    def action_space(self, agent: str) -> spaces.Space:
        if self.hetero and agent == "agent_1":
            return spaces.Discrete(4)
        return spaces.Discrete(3)

    def target(self) -> int:
        return (self.t // 3) % 3

    def _mask(self) -> np.ndarray:
        # action 1 is unavailable at odd steps
        return np.array([1, self.t % 2 == 0, 1], dtype=np.int8)

    def _obs(self) -> dict[str, Any]:
        one_hot = np.eye(3, dtype=np.float32)[self.target()]
        if self.mask_in_obs:
            return {agent: {"observation": one_hot.copy(), "action_mask": self._mask()} for agent in self.agents}
        return {agent: one_hot.copy() for agent in self.agents}

    def _infos(self) -> dict[str, dict]:
        if not self.with_mask or self.mask_in_obs:
            return {agent: {} for agent in self.agents}
        return {agent: {"action_mask": self._mask()} for agent in self.agents}

    def state(self) -> np.ndarray:
        if not self.with_state:
            raise NotImplementedError
        return np.array([self.t / 10.0, float(self.target())], dtype=np.float32)

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        self.agents = list(self.possible_agents)
        self.t = 0
        self.reward_log = []
        self.action_log = []
        return self._obs(), self._infos()

    def step(self, actions: dict) -> tuple[dict, dict, dict, dict, dict]:
        target = self.target()
        rewards = {
            agent: 0.1 * self.t + (1.0 + int(agent[-1]) / 10.0) * (int(actions[agent]) == target) for agent in self.agents
        }
        self.reward_log.append(dict(rewards))
        self.action_log.append({agent: int(action) for agent, action in actions.items()})
        self.t += 1
        terminations = {agent: agent == self.die_agent and self.t == self.die_step for agent in self.agents}
        truncations = {agent: self.t >= self.max_steps and not terminations[agent] for agent in self.agents}
        observations = self._obs()
        infos = self._infos()
        self.agents = [a for a in self.agents if not (terminations[a] or truncations[a])]
        return observations, rewards, terminations, truncations, infos


def force_skip(model: LazyMAPPO, skip: int) -> None:
    """Make the skip head choose ``skip`` with probability ~1."""
    with th.no_grad():
        model.policy.skip_net.weight.zero_()
        model.policy.skip_net.bias.fill_(-30.0)
        model.policy.skip_net.bias[skip] = 30.0


def make_model(env_kwargs: dict | None = None, **kwargs) -> LazyMAPPO:
    # pretrain_fraction=0: these models test the constrained phase from their first step (the pre-training that a
    # target above 0 starts with by default has tests of its own: test_mappo_pretraining.py)
    params = dict(n_envs=1, max_skip=2, n_steps=10, batch_size=8, n_epochs=1, gamma=GAMMA, seed=0, pretrain_fraction=0.0)
    params.update(kwargs)
    return LazyMAPPO("MlpPolicy", lambda: TargetMatchEnv(**(env_kwargs or {})), **params)


def test_test_env_passes_the_parallel_api_test():
    parallel_api_test(TargetMatchEnv(), num_cycles=30)
    parallel_api_test(TargetMatchEnv(with_state=True, with_mask=True), num_cycles=30)
    parallel_api_test(TargetMatchEnv(mask_in_obs=True), num_cycles=30)


def test_rollout_defaults_are_primitive_steps_converted_to_decisions_at_the_target():
    # 128 primitive steps: round(128 * 0.6) decisions at eps 0.4
    assert make_model(n_steps=None).n_steps == 128
    assert make_model(n_steps=None, target_skip_ratio=0.4).n_steps == 77
    assert make_model(n_steps=None, target_skip_ratio=0.6).n_steps == 51
    # the epochs likewise: 5 converted at the target keeps the gradient steps per primitive step
    assert [make_model(n_epochs=None, target_skip_ratio=eps).n_epochs for eps in (0.0, 0.2, 0.4)] == [5, 6, 8]
    assert make_model(n_epochs=3, target_skip_ratio=0.4).n_epochs == 3


def test_bad_inputs():
    with pytest.raises(ValueError, match=r"agent_1.*Discrete\(4\).*pad_action_space_v0"):
        LazyMAPPO("MlpPolicy", lambda: TargetMatchEnv(hetero=True), n_envs=1)
    with pytest.raises(TypeError, match="aec_to_parallel"):
        LazyMAPPO("MlpPolicy", lambda: parallel_to_aec(TargetMatchEnv()), n_envs=1)
    with pytest.raises(TypeError, match="ParallelEnv"):
        LazyMAPPO("MlpPolicy", lambda: "not an env", n_envs=1)
    with pytest.raises(ValueError, match="target_skip_ratio"):
        make_model(target_skip_ratio=0.9)


class AppearingAgentEnv(TargetMatchEnv):
    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        observations, infos = super().reset(seed, options)
        self.agents = ["agent_0", "agent_1"]
        return {a: observations[a] for a in self.agents}, {a: infos[a] for a in self.agents}

    def step(self, actions: dict) -> tuple[dict, dict, dict, dict, dict]:
        actions = {**actions, "agent_2": 0}
        self.agents = list(self.possible_agents)
        return super().step(actions)


def test_agents_appearing_mid_episode_raise():
    model = LazyMAPPO("MlpPolicy", AppearingAgentEnv, n_envs=1, n_steps=4, max_skip=0)
    with pytest.raises(RuntimeError, match="appeared mid-episode"):
        model.collect_rollouts()


def test_queue_semantics_count_actor_rows():
    # n_steps counts decisions per agent: 3 decisions of 3 steps each end the rollout after primitive step 6
    model = make_model(env_kwargs=dict(die_agent=None, max_steps=100), n_steps=3)
    force_skip(model, 2)
    rows: list[int] = []
    model.policy.mlp_extractor.policy_net.register_forward_hook(lambda module, inputs, output: rows.append(inputs[0].shape[0]))
    model.collect_rollouts()
    # the actor runs at steps 0, 3 and 6 on all three agents, never on the two skipped steps in between
    assert rows == [3, 3, 3]
    assert model.num_decisions == 9
    data = model.rollout_buffer.data
    # steps 0 and 3 give full decisions of 3 steps; the one made at step 6 is still pending at the rollout's end:
    # it carries over to the next rollout instead of being cut short
    assert (
        sorted(zip(data["start_times"].tolist(), data["primitive_steps"].tolist(), strict=True)) == [(0, 3)] * 3 + [(3, 3)] * 3
    )
    assert all(pending.start_time == 6 and pending.steps == 1 for pending in model._pending[0].values())
    # the env saw the same action on the three steps of each decision
    env = model.env.envs[0]
    for agent in env.possible_agents:
        assert env.action_log[0][agent] == env.action_log[1][agent] == env.action_log[2][agent]
    # skip-ratio cost of each decision: 1 - (1 - eps) * n
    np.testing.assert_allclose(data["costs"], 1.0 - data["primitive_steps"])


def test_max_skip_zero_is_mappo_deciding_every_step():
    model = make_model(env_kwargs=dict(die_agent=None, max_steps=100), max_skip=0, n_steps=5)
    rows: list[int] = []
    model.policy.mlp_extractor.policy_net.register_forward_hook(lambda module, inputs, output: rows.append(inputs[0].shape[0]))
    model.collect_rollouts()
    assert rows == [3] * 5
    assert (model.rollout_buffer.data["primitive_steps"] == 1).all()


def test_per_agent_discounted_rewards_and_dead_agent_masking():
    # 3 decisions per agent slot (9 rows): made at steps 0, 3, 6 and 9 (agent_2 dies at 4), ending after step 9
    model = make_model(n_steps=3)
    force_skip(model, 2)
    model.collect_rollouts()
    assert model.num_timesteps == 10
    data = model.rollout_buffer.data
    env = model.env.envs[0]
    # the episode is 10 steps long and the rollout 10 steps: the env is reset at its end; the log is of the
    # next episode, so recompute rewards from the recorded decisions' actions instead
    for row in range(len(data["rewards"])):
        agent = f"agent_{data['agent_indices'][row]}"
        start, n = int(data["start_times"][row]), int(data["primitive_steps"][row])
        action = int(data["actions"][row][1])
        expected = 0.0
        for i in range(n):
            t = start + i
            target = (t // 3) % 3
            expected += GAMMA**i * (0.1 * t + (1.0 + int(agent[-1]) / 10.0) * (action == target))
        if data["dones"][row] and agent != "agent_2":
            continue  # truncated at step 10: a bootstrap was added (checked in its own test)
        assert data["rewards"][row] == pytest.approx(expected, rel=1e-5), (agent, start, n)
        assert data["discounts"][row] == pytest.approx(GAMMA**n)
    # agent_2 dies at step 4 (decisions at 0 and 3; the second is cut to 1 step and ends its episode)
    dead = data["agent_indices"] == 2
    assert data["start_times"][dead].tolist() == [0, 3]
    assert data["primitive_steps"][dead].tolist() == [3, 1]
    assert data["dones"][dead].tolist() == [False, True]
    # the others go on deciding at 6 and 9 (cut to 1 step by truncation at 10)
    for agent_idx in (0, 1):
        stream = data["agent_indices"] == agent_idx
        assert data["start_times"][stream].tolist() == [0, 3, 6, 9]
        assert data["dones"][stream].tolist() == [False, False, False, True]
    assert len(env.reward_log) == 0  # reset after everyone was done
    # the dead agent's slot of the fallback global state is zero after its death: critic inputs at step 6
    # hold [obs (3), state = 3 agents x obs (9), fraction, ...]
    at_six = data["start_times"] == 6
    states = model.rollout_buffer.critic_data["state"][at_six]
    assert states.shape[1] == 9
    assert (states[:, 6:9] == 0).all() and (states[:, :6] != 0).any()
    # the dead agent is out of the losses: no advantage rows after its last decision
    assert dead.sum() == 2


def test_critic_observation_layout():
    box = spaces.Box(0.0, 10.0, shape=(3,), dtype=np.float32)
    critic_space = critic_observation_space(box, spaces.Box(0.0, 10.0, shape=(2,), dtype=np.float32), 3, True)
    policy = LazyMAPPOPolicy(
        box, composite_action_space(spaces.Discrete(3), 2), lambda _: 1e-3, critic_observation_space=critic_space
    )
    rows = policy.critic_observation(
        np.array([[1, 2, 3], [4, 5, 6]], dtype=np.float32),
        np.array([[7, 8], [9, 10]], dtype=np.float32),
        np.array([0.5, 0.0]),
        np.array([2, 0]),
    )
    np.testing.assert_allclose(rows["observation"], [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_allclose(rows["state"], [[7, 8], [9, 10]])
    np.testing.assert_allclose(rows["skipping"], [[0.5], [0.0]])
    np.testing.assert_allclose(rows["agent_id"], [[0, 0, 1], [1, 0, 0]])
    # the default critic extractor (SB3's CombinedExtractor) flattens the keys in the Dict's (sorted) order
    assert policy.critic_features_extractor.features_dim == 3 + 3 + 1 + 2
    features = policy.critic_features_extractor({key: th.as_tensor(value) for key, value in rows.items()})
    np.testing.assert_allclose(features.numpy(), [[0, 0, 1, 1, 2, 3, 0.5, 7, 8], [1, 0, 0, 4, 5, 6, 0.0, 9, 10]])
    # in training, with env.state(): [own obs, env.state(), fraction of agents whose queue is non-empty]
    model = make_model(env_kwargs=dict(with_state=True, die_agent=None, max_steps=100), n_steps=3, max_skip=2)
    force_skip(model, 1)
    model._reset_all()
    # make agent_1 decide a step later than the others: it is alone deciding at step 1
    model._decide()
    model._pending[0]["agent_1"].planned_steps = 1
    model._step_envs()
    model._decide()
    pending = model._pending[0]["agent_1"]
    np.testing.assert_allclose(pending.critic_observation["observation"], [1, 0, 0])
    np.testing.assert_allclose(pending.critic_observation["state"], [0.1, 0.0])
    np.testing.assert_allclose(pending.critic_observation["skipping"], [2 / 3])


def test_truncation_is_bootstrapped_with_the_discounted_value():
    model = make_model(env_kwargs=dict(die_agent=None, max_steps=4), n_steps=2, normalize_value=False)
    force_skip(model, 2)
    with th.no_grad():
        model.policy.value_net.weight.zero_()
        model.policy.value_net.bias.fill_(5.0)
    model.collect_rollouts()
    data = model.rollout_buffer.data
    # decisions at 0 (3 steps) and 3 (1 step, truncated at step 4: reward + gamma * V(s_4))
    last = data["start_times"] == 3
    assert data["dones"][last].all()
    for row in np.flatnonzero(last):
        agent = int(data["agent_indices"][row])
        action = int(data["actions"][row][1])
        reward = 0.3 + (1.0 + agent / 10.0) * (action == 1)
        assert data["rewards"][row] == pytest.approx(reward + GAMMA * 5.0, rel=1e-5)
        # ... and GAE does not look past it: the advantage is the bootstrapped reward minus V
        assert data["advantages"][row] == pytest.approx(reward + GAMMA * 5.0 - 5.0, rel=1e-5)
    # a termination (agent_2 dying) is not bootstrapped
    model = make_model(env_kwargs=dict(die_step=1), n_steps=1, normalize_value=False)
    with th.no_grad():
        model.policy.value_net.weight.zero_()
        model.policy.value_net.bias.fill_(5.0)
    model.collect_rollouts()
    data = model.rollout_buffer.data
    dead = np.flatnonzero(data["agent_indices"] == 2)[0]
    action = int(data["actions"][dead][1])
    assert data["rewards"][dead] == pytest.approx(1.2 * (action == 0))
    assert data["advantages"][dead] == pytest.approx(1.2 * (action == 0) - 5.0)


@pytest.mark.parametrize("mask_kwargs", [dict(with_mask=True), dict(mask_in_obs=True)])
def test_unavailable_queued_action_forces_a_new_decision(mask_kwargs):
    model = make_model(env_kwargs=dict(**mask_kwargs, die_agent=None, max_steps=100), n_steps=6)
    force_skip(model, 2)
    # make every agent pick action 1 whenever it is allowed
    with th.no_grad():
        model.policy.action_net.weight.zero_()
        model.policy.action_net.bias.copy_(th.tensor([0.0, 30.0, 0.0]))
    rows: list[int] = []
    model.policy.mlp_extractor.policy_net.register_forward_hook(lambda module, inputs, output: rows.append(inputs[0].shape[0]))
    model.collect_rollouts()
    # step 0: decide, pick 1 (allowed); step 1: 1 is masked -> decide afresh (never picks the masked 1)
    assert rows[:2] == [3, 3]
    env = model.env.envs[0]
    for t, actions in enumerate(env.action_log):
        if t % 2 == 1:
            assert 1 not in actions.values()
    data = model.rollout_buffer.data
    first = data["start_times"] == 0
    assert (data["primitive_steps"][first] == 1).all()
    assert "masks" in data


def test_alpha_moves_and_is_saved(tmp_path):
    model = make_model(
        env_kwargs=dict(die_agent=None, max_steps=100),
        max_skip=2,
        target_skip_ratio=0.6,
        alpha_lr=1.0,
        alpha_update_interval=1,
    )
    force_skip(model, 0)
    model.learn(20)
    assert model.alpha > 0.0
    assert model.lagrangian_callback.n_adjustments >= 1
    path = tmp_path / "mappo.pt"
    model.save(str(path))
    loaded = LazyMAPPO.load(str(path), lambda: TargetMatchEnv(die_agent=None, max_steps=100))
    assert loaded.alpha == model.alpha
    assert loaded.num_timesteps == model.num_timesteps
    assert loaded._n_gradient_steps == model._n_gradient_steps
    assert loaded.lagrangian_callback.n_adjustments == model.lagrangian_callback.n_adjustments
    for a, b in zip(loaded.policy.parameters(), model.policy.parameters(), strict=True):
        assert th.equal(a, b)
    assert loaded.policy.optimizer.state_dict()["state"].keys() == model.policy.optimizer.state_dict()["state"].keys()
    assert float(loaded.value_normalizer.mean) == float(model.value_normalizer.mean)
    obs = {agent: np.eye(3, dtype=np.float32)[0] for agent in ["agent_0", "agent_1"]}
    assert loaded.predict(obs) == model.predict(obs)


def test_simple_spread_smoke(tmp_path):
    from mpe2 import simple_spread_v3

    model = LazyMAPPO(
        "MlpPolicy",
        lambda: simple_spread_v3.parallel_env(N=3, max_cycles=25, continuous_actions=False),
        n_envs=2,
        max_skip=2,
        target_skip_ratio=0.4,
        n_steps=50,
        batch_size=64,
        n_epochs=2,
        alpha_update_interval=2,
        seed=0,
    )
    assert model.env.has_state and model.env.state_dim == 54
    assert model.policy.critic_features_extractor.features_dim == 18 + 54 + 1
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(300)
    assert model.num_timesteps >= 300
    log = (tmp_path / "progress.csv").read_text()
    for key in ("lazyact/skip_ratio", "lazyact/alpha", "lazyact/decisions", "rollout/ep_rew_mean"):
        assert key in log
    assert 0 < model.num_decisions < 300 * 3


def test_one_batched_actor_forward_over_all_envs():
    model = make_model(env_kwargs=dict(die_agent=None, max_steps=100), n_envs=2, n_steps=3)
    force_skip(model, 2)
    rows: list[int] = []
    model.policy.mlp_extractor.policy_net.register_forward_hook(lambda module, inputs, output: rows.append(inputs[0].shape[0]))
    model.collect_rollouts()
    assert rows == [6, 6, 6]
    assert model.num_timesteps == 14


def test_value_normalisation_stores_real_values_and_trains_on_normalised_targets():
    model = make_model(env_kwargs=dict(die_agent=None, max_steps=100), n_steps=10, max_skip=0)
    model.learn(10)
    mean, std = model._value_scale()
    assert mean != 0.0
    # the buffer's values are V = mean + std * v_normalised (with the statistics of the rollout's time)
    model.rollout_buffer.reset()
    model.collect_rollouts()
    data = model.rollout_buffer.data
    with th.no_grad():
        critic_data = model.rollout_buffer.critic_data
        normalised, _ = model.policy.values({key: th.as_tensor(value) for key, value in critic_data.items()})
    np.testing.assert_allclose(data["values"], normalised.numpy() * std + mean, rtol=1e-4, atol=1e-4)
    batch = next(model.rollout_buffer.get(10_000, (mean, std)))
    # (mini-batches are shuffled)
    np.testing.assert_allclose(np.sort(batch.returns.numpy()), np.sort((data["returns"] - mean) / std), rtol=1e-4, atol=1e-4)


def test_evaluation_runs_queues_without_the_critic():
    model = make_model(env_kwargs=dict(die_agent=None, max_steps=9))
    force_skip(model, 2)
    critic_rows: list[int] = []
    model.policy.critic_features_extractor.register_forward_hook(
        lambda module, inputs, output: critic_rows.append(inputs[0].shape[0])
    )
    result = evaluate_lazy_mappo(model, lambda: TargetMatchEnv(die_agent=None, max_steps=9), n_eval_episodes=2)
    assert critic_rows == []
    assert result["episode_lengths"] == [9, 9]
    assert result["inferences"] == 2 * 3 * 3 and result["forward_calls"] == 2 * 3
    assert result["skip_ratio"] == pytest.approx(2 / 3)
    assert result["agent_steps"] == 2 * 9 * 3
    # with a dying agent and masks
    model = make_model(env_kwargs=dict(mask_in_obs=True))
    result = evaluate_lazy_mappo(model, lambda: TargetMatchEnv(mask_in_obs=True), n_eval_episodes=1, deterministic=False)
    assert result["agent_steps"] == 10 + 10 + 4


def test_continuous_actions_on_simple_spread():
    from mpe2 import simple_spread_v3

    model = LazyMAPPO(
        "MlpPolicy",
        lambda: simple_spread_v3.parallel_env(N=2, max_cycles=10, continuous_actions=True),
        n_envs=1,
        max_skip=1,
        n_steps=12,
        batch_size=8,
        n_epochs=1,
        seed=0,
    )
    assert isinstance(model.env.action_space, spaces.Box)
    model.learn(12)
    data = model.rollout_buffer.data
    assert data["actions"].shape[1] == 1 + 5
    assert model.ep_info_buffer[0]["l"] == 10


def test_the_constraint_moves_the_skip_ratio_from_a_policy_that_skips_nothing():
    from sb3_lazyact.common.lagrangian import skip_ratio

    ratios = {}
    for target, skip_lr_decay in ((0.0, True), (0.5, True), (0.5, False)):
        model = LazyMAPPO(
            "MlpPolicy",
            lambda: TargetMatchEnv(die_agent=None, max_steps=30),
            n_envs=2,
            max_skip=2,
            target_skip_ratio=target,
            n_steps=60,
            batch_size=90,
            n_epochs=4,
            alpha_lr=1.0,
            alpha_update_interval=4,
            learning_rate=1e-3,
            seed=0,
            policy_kwargs=dict(initial_no_skip_prob=0.95),
            skip_lr_decay=skip_lr_decay,
            lr_decay=False,  # the rest of the network at a constant rate: the skip head's decay alone is compared
        )
        model.learn(120)
        assert skip_ratio(model.rollout_buffer.data["primitive_steps"]) < 0.1
        model.learn(120 * 19, reset_num_timesteps=False)
        ratios[target, skip_lr_decay] = skip_ratio(model.rollout_buffer.data["primitive_steps"])
        assert (model.alpha > 1.0) == (target > 0)
    # at a constant rate the skip head moves furthest; skip_lr_decay=True (a linear fall of its rate to 0 over the
    # call) halves its total step, and the ratio still moves well above the unconstrained one (measured: 0.33, 0.24
    # and 0.07)
    assert ratios[0.5, False] > 0.3, ratios
    assert ratios[0.5, True] > ratios[0.0, True] + 0.12, ratios


def test_options_pid_constant_cost_and_skip_learning_rate(tmp_path):
    from sb3_lazyact.common.lagrangian import PIDLagrangianCallback

    model = make_model(
        env_kwargs=dict(die_agent=None, max_steps=100),
        target_skip_ratio=0.5,
        alpha_kp=2.0,
        alpha_update_interval=1,
        cost_type="constant",
        cost_horizon="discounted",
        skip_lr_scale=5.0,
        learning_rate=1e-3,
    )
    assert isinstance(model.lagrangian_callback, PIDLagrangianCallback)
    assert [group["lr"] for group in model.policy.optimizer.param_groups] == [1e-3, pytest.approx(5e-3)]
    assert model.policy.optimizer.param_groups[1]["params"] == list(model.policy.skip_net.parameters())
    force_skip(model, 0)
    model.learn(20)
    assert (model.rollout_buffer.data["costs"] == 1.0).all()
    assert model.alpha > 0.0
    model.save(str(tmp_path / "pid.pt"))
    loaded = LazyMAPPO.load(str(tmp_path / "pid.pt"), lambda: TargetMatchEnv(die_agent=None, max_steps=100))
    assert isinstance(loaded.lagrangian_callback, PIDLagrangianCallback)
    assert loaded.alpha == model.alpha and loaded.lagrangian_callback.integral == model.lagrangian_callback.integral
    with pytest.raises(ValueError, match="cost_type"):
        make_model(cost_type="bad")


def test_from_mappo_starts_acting_as_the_pretrained_mappo_and_fine_tunes(tmp_path):
    env_fn = lambda: TargetMatchEnv(die_agent=None)  # noqa: E731
    mappo = make_model(env_kwargs=dict(die_agent=None), max_skip=0, n_steps=12, learning_rate=3e-3)
    mappo.learn(120)
    mappo.save(str(tmp_path / "mappo.pt"))
    lazy = LazyMAPPO.from_mappo(
        str(tmp_path / "mappo.pt"), env_fn, max_skip=2, target_skip_ratio=0.4, initial_no_skip_prob=0.99
    )
    assert lazy.max_skip == 2 and lazy.learning_rate == 3e-3 and lazy.num_timesteps == 0
    # the MAPPO's 12 steps in decisions at eps 0.4: round(12 * 0.6); the mini-batch counts decisions in both
    assert (lazy.n_steps, lazy.batch_size) == (7, 8)
    assert LazyMAPPO.from_mappo(mappo, env_fn, target_skip_ratio=0.4, n_steps=12).n_steps == 12
    # 1 - eps as many mini-batches per rollout: the epochs scale by 1 / (1 - eps) (the MAPPO's gradient steps per
    # primitive step), unless given
    assert (mappo.n_epochs, lazy.n_epochs) == (1, 2)  # round(1 / 0.6)
    assert LazyMAPPO.from_mappo(mappo, env_fn, target_skip_ratio=0.4, n_epochs=1).n_epochs == 1
    assert LazyMAPPO.from_mappo(mappo, env_fn, target_skip_ratio=0.0).n_epochs == 1
    # by default the skip head starts as LazyPPO.from_ppo's: the maximum-entropy pi_k at the target (the MAPPO's own
    # P(k = 0) = 0.99 of target 0 does not carry over)
    default = LazyMAPPO.from_mappo(mappo, env_fn, max_skip=2, target_skip_ratio=0.4)
    assert "initial_no_skip_prob" not in default.policy_kwargs
    with th.no_grad():
        probs = default.policy.distribution(th.as_tensor(np.eye(3, dtype=np.float32))).skip_distribution.distribution.probs
    mean_skip = (probs * th.arange(3)).sum(dim=1)
    th.testing.assert_close(mean_skip / (mean_skip + 1), th.full((3,), 0.4))
    observations = th.as_tensor(np.eye(3, dtype=np.float32))
    with th.no_grad():
        pretrained = mappo.policy.distribution(observations)
        converted = lazy.policy.distribution(observations)
        skips = th.zeros(3)
        for k in range(3):  # the action does not depend on k at first
            th.testing.assert_close(
                converted.action_distribution(skips + k).distribution.probs,
                pretrained.action_distribution(skips).distribution.probs,
            )
        th.testing.assert_close(converted.skip_distribution.distribution.probs[:, 0], th.full((3,), 0.99))
        critic_space = mappo.policy.critic_observation_space
        critic_obs = {key: th.as_tensor(np.stack([critic_space[key].sample() for _ in range(4)])) for key in critic_space}
        th.testing.assert_close(lazy.policy.values(critic_obs)[0], mappo.policy.values(critic_obs)[0])
    assert lazy.value_normalizer.mean == pytest.approx(mappo.value_normalizer.mean)
    # trainable="heads" leaves the MLPs as they were; "all" moves them
    heads = LazyMAPPO.from_mappo(mappo, env_fn, target_skip_ratio=0.4, trainable="heads")
    actor_before = [p.clone() for p in heads.policy.mlp_extractor.policy_net.parameters()]
    skip_before = heads.policy.skip_net.weight.clone()
    heads.learn(36)
    assert all(th.equal(a, b) for a, b in zip(actor_before, heads.policy.mlp_extractor.policy_net.parameters(), strict=True))
    assert not th.equal(skip_before, heads.policy.skip_net.weight)
    heads.save(str(tmp_path / "heads.pt"))
    assert LazyMAPPO.load(str(tmp_path / "heads.pt"), env_fn).trainable == "heads"
    lazy.learn(36)
    assert not all(
        th.equal(a, b)
        for a, b in zip(
            mappo.policy.mlp_extractor.policy_net.parameters(), lazy.policy.mlp_extractor.policy_net.parameters(), strict=True
        )
    )
    # bad input
    with pytest.raises(ValueError, match="max_skip=0"):
        LazyMAPPO.from_mappo(lazy, env_fn)
    with pytest.raises(TypeError, match="must be a LazyMAPPO"):
        LazyMAPPO.from_mappo(object(), env_fn)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="trainable must be one of"):
        LazyMAPPO.from_mappo(mappo, env_fn, trainable="last")
    with pytest.raises(ValueError, match="env mismatch"):
        LazyMAPPO.from_mappo(mappo, lambda: TargetMatchEnv(die_agent=None, with_state=True))
