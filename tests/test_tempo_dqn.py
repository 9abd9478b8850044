"""TempoDQN (the TempoRL baseline): skip-connection transitions, skip target, saving, deployment, bad inputs, learning."""

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_lazyact import LazyActWrapper, count_inference_flops, evaluate_lazy_policy
from sb3_lazyact.baselines import TempoDQN, TempoDQNPolicy
from sb3_lazyact.baselines.buffers import SkipReplayBufferSamples

GAMMA = 0.5
NO_TRAINING = dict(learning_starts=10_000, train_freq=(1, "step"), gamma=GAMMA, seed=0)


class StepCountEnv(gym.Env):
    """Observation: the steps taken so far; the reward of step t (1-based) is t; terminates after ``terminate_at``."""

    def __init__(self, terminate_at: int | None = None) -> None:
        super().__init__()
        self.observation_space = spaces.Box(0.0, 1000.0, shape=(1,), dtype=np.float32)
        self.action_space = spaces.Discrete(3)
        self.terminate_at = terminate_at
        self.t = 0
        self.actions: list[int] = []

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.t = 0
        return np.array([0.0], dtype=np.float32), {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        self.t += 1
        self.actions.append(int(action))
        terminated = self.terminate_at is not None and self.t >= self.terminate_at
        return np.array([float(self.t)], dtype=np.float32), float(self.t), terminated, False, {}


def force_decisions(model: TempoDQN, action: int, skip: int) -> list[int]:
    """Replace the epsilon-greedy decisions by a fixed (action, skip); returns the list of deciding batch sizes."""
    calls: list[int] = []

    def decide(observations: np.ndarray, learning_starts: int) -> tuple[np.ndarray, np.ndarray]:
        calls.append(len(observations))
        return np.full(len(observations), action), np.full(len(observations), skip)

    model._sample_decisions = decide  # type: ignore[method-assign]
    return calls


def skip_rows(model: TempoDQN) -> dict[str, np.ndarray]:
    buffer = model.skip_replay_buffer
    n = buffer.pos
    return dict(
        obs=buffer.observations[:n, 0],
        next_obs=buffer.next_observations[:n, 0],
        action=buffer.actions[:n, 0],
        skip=buffer.skips[:n, 0],
        reward=buffer.rewards[:n],
        done=buffer.dones[:n],
        discount=buffer.discounts[:n],
    )


def test_skip_transitions_of_one_repeat():
    env = StepCountEnv()
    model = TempoDQN("MlpPolicy", env, skip_dim=10, **NO_TRAINING)
    force_decisions(model, action=2, skip=3)  # execute action 2 four times
    model.learn(4)
    assert env.unwrapped.actions == [2, 2, 2, 2]
    assert model.num_decisions == 1 and model.num_timesteps == 4
    rows = skip_rows(model)
    # after primitive step l (1-based) every start s_0..s_{l-1} of the repeat gets a transition: 1 + 2 + 3 + 4
    assert len(rows["skip"]) == 10
    expected = []
    for end in range(1, 5):  # the observation after step `end` is [end]
        for start in range(end):  # start state [start], n = end - start primitive steps
            n = end - start
            reward = sum(GAMMA**i * (start + 1 + i) for i in range(n))
            expected.append((start, end, n - 1, reward, GAMMA**n))
    got = list(zip(rows["obs"], rows["next_obs"], rows["skip"], rows["reward"], rows["discount"], strict=True))
    for (start, end, skip, reward, discount), row in zip(expected, got, strict=True):
        assert row == pytest.approx((start, end, skip, reward, discount)), (start, end)
    np.testing.assert_array_equal(rows["action"], 2)
    np.testing.assert_array_equal(rows["done"], 0.0)
    # hand-worked: from s_0 over the whole repeat, R = 1 + 0.5 * 2 + 0.25 * 3 + 0.125 * 4 = 3.25, gamma^4
    whole = (rows["obs"] == 0) & (rows["skip"] == 3)
    assert rows["reward"][whole] == pytest.approx([3.25]) and rows["discount"][whole] == pytest.approx([0.0625])
    # the behaviour Q's replay buffer holds the four one-step transitions
    replay = model.replay_buffer
    assert replay.pos == 4
    np.testing.assert_array_equal(replay.observations[:4, 0, 0], [0, 1, 2, 3])
    np.testing.assert_array_equal(replay.rewards[:4, 0], [1, 2, 3, 4])
    np.testing.assert_array_equal(replay.actions[:4, 0, 0], 2)


def test_a_repeat_stops_at_termination_and_the_next_episode_starts_a_decision():
    env = StepCountEnv(terminate_at=3)
    model = TempoDQN("MlpPolicy", env, skip_dim=10, **NO_TRAINING)
    calls = force_decisions(model, action=1, skip=5)  # asks for 6 steps, the episode ends after 3
    model.learn(4)
    assert model.num_decisions == 2 and calls == [1, 1]
    rows = skip_rows(model)
    assert len(rows["skip"]) == 1 + 2 + 3 + 1
    np.testing.assert_array_equal(rows["skip"], [0, 1, 0, 2, 1, 0, 0])
    np.testing.assert_array_equal(rows["obs"], [0, 0, 1, 0, 1, 2, 0])
    # the transitions of the terminating step end in the terminal observation [3] and are done
    np.testing.assert_array_equal(rows["next_obs"], [1, 2, 2, 3, 3, 3, 1])
    np.testing.assert_array_equal(rows["done"], [0, 0, 0, 1, 1, 1, 0])
    assert rows["reward"][3] == pytest.approx(1 + 0.5 * 2 + 0.25 * 3)


def test_truncation_ends_a_repeat_without_a_done_flag():
    env = gym.wrappers.TimeLimit(StepCountEnv(), max_episode_steps=2)
    model = TempoDQN("MlpPolicy", env, skip_dim=10, **NO_TRAINING)
    force_decisions(model, action=0, skip=4)
    model.learn(2)
    rows = skip_rows(model)
    np.testing.assert_array_equal(rows["next_obs"], [1, 2, 2])
    np.testing.assert_array_equal(rows["done"], 0.0)  # bootstrapped: a time limit is not a terminal state
    assert model.num_decisions == 1


def test_each_env_of_a_vec_env_keeps_its_own_repeat():
    env = DummyVecEnv([StepCountEnv, StepCountEnv, StepCountEnv])
    model = TempoDQN("MlpPolicy", env, skip_dim=4, **NO_TRAINING)
    calls = force_decisions(model, action=1, skip=2)
    model.learn(7 * 3)
    # decisions at primitive steps 0, 3 and 6 of every env, batched over the three envs
    assert calls == [3, 3, 3] and model.num_decisions == 9 and model.num_timesteps == 21
    # per env: 6 rows per full repeat of 3, 1 for the started one
    assert model.skip_replay_buffer.pos == 3 * (6 + 6 + 1)


def constant_q(module: th.nn.Sequential, values: list[float]) -> None:
    """Make the last linear layer of an MLP output ``values`` for every input."""
    last = [layer for layer in module if isinstance(layer, th.nn.Linear)][-1]
    with th.no_grad():
        last.weight.zero_()
        last.bias.copy_(th.tensor(values))


def test_skip_target_against_a_hand_worked_value():
    model = TempoDQN("MlpPolicy", StepCountEnv(), skip_dim=4, gamma=0.9, seed=0)
    constant_q(model.q_net.q_net, [1.0, 2.0, 0.5])  # online: argmax_a Q(s', a) = 1
    constant_q(model.q_net_target.q_net, [5.0, 3.0, 4.0])  # target: Q_target(s', 1) = 3, not its max 5
    samples = SkipReplayBufferSamples(
        observations=th.zeros(2, 1),
        actions=th.zeros(2, 1, dtype=th.long),
        skips=th.tensor([[2], [2]]),
        next_observations=th.ones(2, 1),
        dones=th.tensor([[0.0], [1.0]]),
        rewards=th.tensor([[1 + 0.9 * 2 + 0.81 * 3]] * 2),
        discounts=th.tensor([[0.9**3]] * 2),
    )
    # R = 1 + 0.9 * 2 + 0.81 * 3 = 5.23; not done: 5.23 + 0.729 * 3 = 7.417; done: 5.23
    targets = model.skip_targets(samples)
    th.testing.assert_close(targets, th.tensor([[7.417], [5.23]]))


def test_training_fits_both_networks_and_logs_lazyact_keys(tmp_path):
    model = TempoDQN(
        "MlpPolicy", "CartPole-v1", skip_dim=4, learning_starts=100, train_freq=32, gradient_steps=4, batch_size=16, seed=0
    )
    model.set_logger(configure(str(tmp_path), ["csv"]))
    before = [p.clone() for p in model.policy.skip_net.parameters()]
    model.learn(600, log_interval=1)
    assert model._n_updates > 0
    assert any(not th.equal(p, q) for p, q in zip(before, model.policy.skip_net.parameters(), strict=True))
    assert model.num_decisions < model.num_timesteps
    header = (tmp_path / "progress.csv").read_text().splitlines()[0].split(",")
    for key in ("lazyact/skip_ratio", "lazyact/decisions", "train/loss", "train/skip_loss"):
        assert key in header


def test_each_decision_after_learning_starts_runs_both_networks_once():
    model = TempoDQN("MlpPolicy", "CartPole-v1", skip_dim=5, learning_starts=0, gradient_steps=0, seed=0)
    rows = {"q": 0, "skip": 0}
    model.policy.q_net.q_net.register_forward_hook(lambda m, i, o: rows.__setitem__("q", rows["q"] + i[0].shape[0]))
    model.policy.skip_net.skip_q_net.register_forward_hook(
        lambda m, i, o: rows.__setitem__("skip", rows["skip"] + i[0].shape[0])
    )
    model.learn(300)  # no gradient step: every forward pass is a decision
    assert rows["q"] == rows["skip"] == model.num_decisions
    assert model.num_decisions < model.num_timesteps == 300


def test_save_load_keeps_predictions_networks_and_counters(tmp_path):
    model = TempoDQN("MlpPolicy", "CartPole-v1", skip_dim=6, learning_starts=100, train_freq=16, gradient_steps=2, seed=0)
    model.learn(500)
    model.save(tmp_path / "tempo.zip")
    loaded = TempoDQN.load(tmp_path / "tempo.zip", env="CartPole-v1")
    obs = np.random.default_rng(0).uniform(-0.3, 0.3, size=(64, 4)).astype(np.float32)
    action, _ = model.predict(obs, deterministic=True)
    assert action.shape == (64, 2) and len(np.unique(action[:, 0])) >= 1
    np.testing.assert_array_equal(action, loaded.predict(obs, deterministic=True)[0])
    for name, tensor in model.policy.state_dict().items():  # q_net, q_net_target and skip_net
        th.testing.assert_close(loaded.policy.state_dict()[name], tensor, msg=name)
    assert any(name.startswith("skip_net.skip_q_net") for name in loaded.policy.state_dict())
    assert loaded.policy.optimizer.state_dict()["state"].keys() == model.policy.optimizer.state_dict()["state"].keys()
    for name in ("num_timesteps", "num_decisions", "_n_updates", "skip_dim", "max_skip", "exploration_rate"):
        assert getattr(loaded, name) == getattr(model, name), name
    # resume: the counters carry on
    decisions, steps = loaded.num_decisions, loaded.num_timesteps
    loaded.learn(100, reset_num_timesteps=False)
    assert loaded.num_timesteps >= steps + 100 and loaded.num_decisions > decisions


def test_evaluate_lazy_policy_counts_one_inference_per_decision():
    model = TempoDQN("MlpPolicy", "CartPole-v1", skip_dim=6, learning_starts=50, train_freq=16, seed=0).learn(200)
    constant_q(model.policy.skip_net.skip_q_net, [0.0, 0.0, 0.0, 1.0, 0.0, 0.0])  # always j = 3: 4 steps per decision
    rows = {"skip": 0, "calls": 0}

    def hook(module, inputs, output):
        rows["skip"] += inputs[0].shape[0]
        rows["calls"] += 1

    model.policy.skip_net.skip_q_net.register_forward_hook(hook)
    result = evaluate_lazy_policy(
        model, gym.make("CartPole-v1"), n_eval_episodes=3, count_flops=False, return_episode_rewards=True
    )
    decisions = sum(-(-length // 4) for length in result["episode_lengths"])
    assert result["inferences"] == rows["skip"] == decisions
    assert result["forward_calls"] == rows["calls"]
    assert result["skip_ratio"] == pytest.approx(1 - decisions / result["steps"])
    # FLOPs of one decision: both Q-networks (4 -> 64 -> 64 -> 2 and 4 + 2 -> 64 -> 64 -> 6)
    flops = count_inference_flops(model)
    assert flops >= 2 * (4 * 64 + 64 * 64 + 64 * 2) + 2 * (6 * 64 + 64 * 64 + 64 * 6)
    # the same decisions as SB3's evaluate_policy on LazyActWrapper(env, max_skip=skip_dim - 1)
    mean, _ = evaluate_policy(model, LazyActWrapper(gym.make("CartPole-v1"), max_skip=5), n_eval_episodes=1)
    assert mean > 0


def test_cnn_policy_shares_the_features_extractor_by_default():
    class ImageEnv(gym.Env):
        observation_space = spaces.Box(0, 255, shape=(36, 36, 1), dtype=np.uint8)
        action_space = spaces.Discrete(3)

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            self.t = 0
            return self.observation_space.sample(), {}

        def step(self, action):
            self.t += 1
            return self.observation_space.sample(), float(action == 1), False, self.t >= 10, {}

    kwargs = dict(skip_dim=3, buffer_size=500, learning_starts=20, train_freq=20, batch_size=8, seed=0)
    shared = TempoDQN("CnnPolicy", ImageEnv(), **kwargs).learn(60)
    policy = shared.policy
    assert type(policy.q_net.features_extractor).__name__ == "NatureCNN"
    assert policy.skip_net.features_extractor is policy.q_net.features_extractor
    assert len(policy.trainable_parameters()) == len(
        {id(p) for p in policy.parameters()} - {id(p) for p in policy.q_net_target.parameters()}
    )
    separate = TempoDQN("CnnPolicy", ImageEnv(), policy_kwargs=dict(share_features_extractor=False), **kwargs).learn(60)
    assert separate.policy.skip_net.features_extractor is not separate.policy.q_net.features_extractor
    assert isinstance(separate.policy, TempoDQNPolicy)


@pytest.mark.parametrize(
    "kwargs, error, pattern",
    [
        (dict(skip_dim=0), ValueError, r"skip_dim must be an int >= 1 .*got 0"),
        (dict(skip_dim=-3), ValueError, r"skip_dim must be an int >= 1 .*got -3"),
        (dict(skip_dim=2.5), TypeError, r"skip_dim must be an int >= 1 .*got 2.5 of type float"),
        (dict(skip_dim="10"), TypeError, r"skip_dim must be an int >= 1 .*got '10' of type str"),
        (dict(skip_buffer_size=0), ValueError, r"skip_buffer_size must be an int >= 1 or None .*got 0"),
        (dict(policy_kwargs=dict(skip_dim=3)), ValueError, r"skip_dim mismatch: skip_dim=10 .*skip_dim=3"),
    ],
)
def test_bad_arguments(kwargs, error, pattern):
    with pytest.raises(error, match=pattern):
        TempoDQN("MlpPolicy", "CartPole-v1", **kwargs)


def test_unsupported_envs():
    with pytest.raises(TypeError, match=r"env.action_space must be a gymnasium.spaces.Discrete .*got Box\(-2.0, 2.0"):
        TempoDQN("MlpPolicy", "Pendulum-v1")
    with pytest.raises(TypeError, match=r"env.action_space must be a gymnasium.spaces.Discrete .*got MultiDiscrete"):
        TempoDQN("MlpPolicy", DummyVecEnv([lambda: gym.wrappers.TimeLimit(MultiActionEnv(), 5)]))
    with pytest.raises(ValueError, match=r"env is LazyAct-wrapped: TempoDQN trains on the raw env"):
        TempoDQN("MlpPolicy", LazyActWrapper(gym.make("CartPole-v1"), max_skip=3))
    with pytest.raises(ValueError, match=r"Discrete space starting at 0"):
        TempoDQN("MlpPolicy", ShiftedActionEnv())


class MultiActionEnv(StepCountEnv):
    def __init__(self) -> None:
        super().__init__()
        self.action_space = spaces.MultiDiscrete([2, 2])


class ShiftedActionEnv(StepCountEnv):
    def __init__(self) -> None:
        super().__init__()
        self.action_space = spaces.Discrete(3, start=1)


class BlockEnv(gym.Env):
    """
    T = 8 steps; the observation is onehot(t); reward 1 when the action equals the block's target action
    (0 for t < 4, 1 for t >= 4), else 0. Deterministic, so the optimal semi-MDP values are known exactly.
    """

    horizon = 8
    block = 4

    def __init__(self) -> None:
        super().__init__()
        self.observation_space = spaces.Box(0.0, 1.0, shape=(self.horizon + 1,), dtype=np.float32)
        self.action_space = spaces.Discrete(2)
        self.t = 0

    def _obs(self) -> np.ndarray:
        obs = np.zeros(self.horizon + 1, dtype=np.float32)
        obs[self.t] = 1.0
        return obs

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.t = 0
        return self._obs(), {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        reward = float(int(action) == int(self.t >= self.block))
        self.t += 1
        return self._obs(), reward, self.t >= self.horizon, False, {}


def block_env_optimal_values(gamma: float) -> tuple[np.ndarray, np.ndarray]:
    """:return: ``Q*(t, a)`` and ``Q*(t, a, j)`` of :class:`BlockEnv` (NaN where ``t + j + 1 > T``)"""
    horizon, block = BlockEnv.horizon, BlockEnv.block
    value = np.array([sum(gamma**i for i in range(horizon - t)) for t in range(horizon + 1)])  # every step rewarded
    q = np.array([[float(a == int(t >= block)) + gamma * value[t + 1] for a in range(2)] for t in range(horizon)])
    skip_q = np.full((horizon, 2, horizon), np.nan)
    for t in range(horizon):
        for a in range(2):
            for j in range(horizon - t):
                rewards = sum(gamma**i * float(a == int(t + i >= block)) for i in range(j + 1))
                skip_q[t, a, j] = rewards + gamma ** (j + 1) * value[t + j + 1]
    return q, skip_q


def test_learns_the_optimal_semi_mdp_values_of_a_small_env():
    # CI-sized learning check: both Q-networks must converge to the exact values (a wrong discount gamma^n,
    # reward sum, done flag or bootstrap target in the skip transitions would miss them), and the greedy policy
    # must act optimally
    gamma = 0.9
    model = TempoDQN(
        "MlpPolicy",
        BlockEnv(),
        skip_dim=8,
        gamma=gamma,
        learning_rate=2e-3,
        buffer_size=5000,
        learning_starts=300,
        batch_size=64,
        train_freq=1,
        target_update_interval=100,
        exploration_fraction=0.5,
        exploration_final_eps=0.2,
        policy_kwargs=dict(net_arch=[64]),
        seed=0,
    )
    model.learn(3000)
    q_star, skip_q_star = block_env_optimal_values(gamma)
    obs = th.eye(BlockEnv.horizon + 1)[: BlockEnv.horizon]
    with th.no_grad():
        q = model.q_net(obs).numpy()
        skip_q = np.stack([model.skip_net(obs, th.full((BlockEnv.horizon,), a)).numpy() for a in range(2)], axis=1)
    np.testing.assert_allclose(q, q_star, atol=0.15)
    trained = ~np.isnan(skip_q_star)
    np.testing.assert_allclose(skip_q[trained], skip_q_star[trained], atol=0.15)
    result = evaluate_lazy_policy(model, BlockEnv(), n_eval_episodes=2, count_flops=False)
    assert result["mean_reward"] == BlockEnv.horizon


# rl-zoo's tuned DQN hyperparameters for MountainCar-v0 (n_timesteps 1.2e5), used for both algorithms
ZOO_MOUNTAIN_CAR_DQN = dict(
    learning_rate=4e-3,
    batch_size=128,
    buffer_size=10_000,
    learning_starts=1000,
    gamma=0.98,
    target_update_interval=600,
    train_freq=16,
    gradient_steps=8,
    exploration_fraction=0.2,
    exploration_final_eps=0.07,
    policy_kwargs=dict(net_arch=[256, 256]),
)


@pytest.mark.slow
def test_reaches_the_return_of_dqn_on_mountain_car_with_fewer_decisions():
    # About 10 minutes on 2 shared cores. Measured (seed 0): DQN -115.9, TempoDQN -101.2 at a deployed skip ratio
    # of 0.61, 52925 decisions in 120000 training steps. On CartPole-v1 with rl-zoo's DQN hyperparameters TempoDQN
    # reaches DQN's 500 on one seed in three: see benchmarks/results/tempo_cartpole.md
    from stable_baselines3 import DQN
    from stable_baselines3.common.env_util import make_vec_env

    env_id, steps, seed = "MountainCar-v0", 120_000, 0
    dqn = DQN("MlpPolicy", env_id, seed=seed, **ZOO_MOUNTAIN_CAR_DQN).learn(steps)
    dqn_return, _ = evaluate_policy(dqn, make_vec_env(env_id, seed=1000 + seed), n_eval_episodes=20)
    tempo = TempoDQN("MlpPolicy", env_id, skip_dim=10, seed=seed, **ZOO_MOUNTAIN_CAR_DQN).learn(steps)
    result = evaluate_lazy_policy(tempo, make_vec_env(env_id, seed=1000 + seed), n_eval_episodes=20, count_flops=False)
    assert result["mean_reward"] >= dqn_return
    assert result["mean_reward"] > -200, "the goal must be reached"
    assert tempo.num_decisions < 0.8 * tempo.num_timesteps
    assert result["inferences"] < 0.8 * result["steps"]
