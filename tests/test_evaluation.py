import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_lazyact import LazyPPO, LazyRunner, evaluate_lazy_policy, make_lazy_vec_env
from tests.envs import ImageEnv


@pytest.fixture(scope="module")
def lazy_model():
    # uniform skip head: skips about K/2 of K/2+1 of the states
    return LazyPPO(
        "MlpPolicy",
        "CartPole-v1",
        max_skip=4,
        n_steps=32,
        batch_size=32,
        seed=0,
        policy_kwargs=dict(initial_no_skip_prob=None),  # a skip head spread over k
    ).learn(64)


class ForwardCounter:
    """Counts the rows that go through a module's forward (batched calls count each observation)."""

    def __init__(self, module):
        self.rows = 0
        self.calls = 0
        module.register_forward_hook(self._hook)

    def _hook(self, module, inputs, output):
        self.calls += 1
        self.rows += inputs[0].shape[0]


@pytest.mark.parametrize("n_envs", [1, 3])
def test_network_runs_once_per_decision_state(lazy_model, n_envs):
    counter = ForwardCounter(lazy_model.policy.skip_net)
    features = ForwardCounter(lazy_model.policy.mlp_extractor.policy_net)
    env = make_lazy_vec_env("CartPole-v1", n_envs=n_envs, max_skip=4, seed=0, lazy_wrapper=False)
    result = evaluate_lazy_policy(lazy_model, env, n_eval_episodes=4, count_flops=False, deterministic=False)
    assert counter.rows == features.rows
    if n_envs == 1:
        assert result["inferences"] == counter.rows
    else:  # the network also ran for the extra and unfinished episodes, which the result does not count
        assert result["inferences"] <= counter.rows
    assert result["forward_calls"] == counter.calls
    assert 0 < result["inferences"] < result["steps"]
    assert result["skip_ratio"] == pytest.approx(1 - result["inferences"] / result["steps"])
    assert result["skip_ratio"] > 0.3


def test_runner_queues_and_decision_states(lazy_model):
    env = gym.make("CartPole-v1")
    runner = LazyRunner(lazy_model, n_envs=1, deterministic=False)
    counter = ForwardCounter(lazy_model.policy.skip_net)
    obs, _ = env.reset(seed=0)
    decisions = 0
    for _ in range(100):
        if runner.queue_lengths() == [0]:
            decisions += 1
        action = runner.act(obs[None])[0]
        obs, _, terminated, truncated, _ = env.step(int(action[0]))
        if terminated or truncated:
            obs, _ = env.reset()
            runner.reset([True])
    assert decisions == runner.inferences == counter.rows
    assert runner.steps == 100


def test_plain_ppo_infers_at_every_step_and_matches_sb3():
    ppo = PPO("MlpPolicy", "CartPole-v1", n_steps=64, batch_size=64, seed=0).learn(64)
    result = evaluate_lazy_policy(ppo, make_vec_env("CartPole-v1", n_envs=1, seed=5), n_eval_episodes=3)
    assert result["inferences"] == result["steps"] and result["skip_ratio"] == 0.0
    mean, _ = evaluate_policy(ppo, make_vec_env("CartPole-v1", n_envs=1, seed=5), n_eval_episodes=3)
    assert result["mean_reward"] == pytest.approx(mean)
    assert result["flops_per_inference"] > 0


@pytest.mark.parametrize("algo", ["PPO", "LazyPPO"])
def test_raw_channel_last_images_are_transposed_like_sb3_does(algo):
    # SB3 trains CNN policies on channel-first images (VecTransposeImage); the raw evaluation env is channel-last
    cnn = dict(features_extractor_kwargs=dict(features_dim=16))
    if algo == "PPO":
        model = PPO("CnnPolicy", ImageEnv(), n_steps=32, batch_size=32, policy_kwargs=cnn, seed=0)
    else:
        env = make_lazy_vec_env(ImageEnv, n_envs=1, max_skip=2, seed=0)
        model = LazyPPO("CnnPolicy", env, max_skip=2, n_steps=32, batch_size=32, policy_kwargs=cnn, seed=0)
    assert model.observation_space.shape == (1, 36, 36)
    result = evaluate_lazy_policy(model, ImageEnv(), n_eval_episodes=2)
    assert result["steps"] == 40 and result["inferences"] <= 40
    if algo == "PPO":
        assert result["inferences"] == 40


def test_flops_scale_with_inferences(lazy_model):
    result = evaluate_lazy_policy(lazy_model, gym.make("CartPole-v1"), n_eval_episodes=2)
    assert result["flops"] == result["flops_per_inference"] * result["inferences"]
    # 4 -> 64 -> 64 MLP, skip head 64 -> 5, action head 64 + 5 -> 2: at least 2 * (4*64 + 64*64) multiply-adds
    assert result["flops_per_inference"] >= 2 * (4 * 64 + 64 * 64)


def test_bad_inputs(lazy_model, tmp_path):
    with pytest.raises(ValueError, match="n_eval_episodes must be an int >= 1, got 0"):
        evaluate_lazy_policy(lazy_model, gym.make("CartPole-v1"), n_eval_episodes=0)
    with pytest.raises(ValueError, match="observation_space mismatch"):
        evaluate_lazy_policy(lazy_model, gym.make("MountainCar-v0"))
    with pytest.raises(ValueError, match="LazyAct-wrapped"):
        evaluate_lazy_policy(lazy_model, make_lazy_vec_env("CartPole-v1", max_skip=4))
    with pytest.raises(TypeError, match="model must be a LazyPPO or PPO"):
        evaluate_lazy_policy(object(), gym.make("CartPole-v1"))
    with pytest.raises(ValueError, match="n_envs"):
        LazyRunner(lazy_model, n_envs=0)
    np.testing.assert_equal(LazyRunner(lazy_model).queue_lengths(), [0])
