"""The skip head's default starting point: at the target skip ratio (maximum entropy), or no skipping at target 0."""

import numpy as np
import pytest
import torch as th
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecNormalize

from sb3_lazyact import LazyPPO, evaluate_lazy_policy, make_lazy_vec_env
from sb3_lazyact.common.policies import default_skip_initialisation, skip_ratio_bias


def _skip_ratio_of(probs: th.Tensor) -> float:
    mean = float((probs * th.arange(len(probs))).sum())
    return mean / (mean + 1.0)


@pytest.mark.parametrize("ratio", [0.05, 0.5, 0.8, 0.85, 0.89])
def test_bias_has_the_asked_skip_ratio_and_maximum_entropy(ratio):
    probs = th.softmax(skip_ratio_bias(9, ratio).double(), dim=0)
    assert abs(_skip_ratio_of(probs) - ratio) < 1e-5
    # any other distribution with the same mean has less entropy: move mass between neighbours keeping the mean
    entropy = float(-(probs * th.log(probs)).sum())
    perturbed = probs.clone()
    middle = 1 + int(th.argmax(th.minimum(th.minimum(probs[:-2], probs[1:-1]), probs[2:])))
    delta = 0.2 * float(probs[middle - 1 : middle + 2].min())
    perturbed[middle - 1] += delta
    perturbed[middle + 1] += delta
    perturbed[middle] -= 2 * delta
    assert abs(_skip_ratio_of(perturbed) - ratio) < 1e-5
    assert float(-(perturbed * th.log(perturbed)).sum()) < entropy


@pytest.mark.parametrize("ratio", [0.0, 0.9, 1.2, -0.1])
def test_bias_refuses_ratios_outside_the_open_range(ratio):
    with pytest.raises(ValueError, match=r"initial_skip_ratio must be in \(0, max_skip / \(max_skip \+ 1\)\)"):
        skip_ratio_bias(9, ratio)


def test_default_initialisation_rule():
    assert default_skip_initialisation(None, 0.6) == {"initial_skip_ratio": 0.6}
    assert default_skip_initialisation({"net_arch": [8]}, 0.0) == {"net_arch": [8], "initial_no_skip_prob": 0.99}
    assert default_skip_initialisation({"initial_no_skip_prob": 0.9}, 0.6) == {"initial_no_skip_prob": 0.9}
    assert default_skip_initialisation({"initial_skip_ratio": 0.3}, 0.6) == {"initial_skip_ratio": 0.3}
    # an explicit None keeps SB3's orthogonal init; the user's dict is not modified
    user = {"initial_no_skip_prob": None}
    assert default_skip_initialisation(user, 0.5) == {"initial_no_skip_prob": None}
    user = {"net_arch": [8]}
    default_skip_initialisation(user, 0.5)
    assert user == {"net_arch": [8]}


def test_both_initialisations_are_refused():
    with pytest.raises(ValueError, match="set initial_no_skip_prob or initial_skip_ratio, not both"):
        LazyPPO("MlpPolicy", "CartPole-v1", policy_kwargs=dict(initial_no_skip_prob=0.9, initial_skip_ratio=0.5))


def _sampled_skip_ratio(model: LazyPPO) -> float:
    result = evaluate_lazy_policy(
        model, make_vec_env("CartPole-v1", n_envs=1, seed=0), n_eval_episodes=3, deterministic=False, count_flops=False
    )
    return result["skip_ratio"]


def _skip_probs(model: LazyPPO) -> th.Tensor:
    obs = np.stack([model.observation_space.sample() for _ in range(32)])
    with th.no_grad():
        distribution = model.policy.get_distribution(model.policy.obs_to_tensor(obs)[0])
    return distribution.skip_distribution.distribution.probs


def test_from_scratch_at_target_zero_starts_without_skipping_and_above_zero_at_the_target():
    plain = LazyPPO("MlpPolicy", "CartPole-v1", max_skip=9, seed=0)
    np.testing.assert_allclose(_skip_probs(plain)[:, 0].numpy(), 0.99, atol=1e-5)
    lazy = LazyPPO("MlpPolicy", "CartPole-v1", max_skip=9, target_skip_ratio=0.7, seed=0)
    assert lazy.policy_kwargs["initial_skip_ratio"] == 0.7
    for probs in _skip_probs(lazy):
        assert abs(_skip_ratio_of(probs) - 0.7) < 1e-5
    assert abs(_sampled_skip_ratio(lazy) - 0.7) < 0.08


def test_from_ppo_starts_at_the_target_and_acts_as_the_ppo():
    ppo = PPO("MlpPolicy", "CartPole-v1", n_steps=64, batch_size=32, seed=0)
    lazy = LazyPPO.from_ppo(ppo, "CartPole-v1", max_skip=9, target_skip_ratio=0.6, seed=0)
    assert abs(_sampled_skip_ratio(lazy) - 0.6) < 0.08
    obs = np.stack([ppo.observation_space.sample() for _ in range(64)])
    np.testing.assert_array_equal(lazy.predict(obs, deterministic=True)[0][:, 1], ppo.predict(obs, deterministic=True)[0])
    legacy = LazyPPO.from_ppo(ppo, "CartPole-v1", max_skip=9, target_skip_ratio=0.6, initial_no_skip_prob=0.99, seed=0)
    np.testing.assert_allclose(_skip_probs(legacy)[:, 0].numpy(), 0.99, atol=1e-5)


def test_evaluation_applies_the_models_observation_normalisation():
    env = VecNormalize(make_vec_env("CartPole-v1", n_envs=2, seed=0), norm_reward=False)
    ppo = PPO("MlpPolicy", env, n_steps=64, batch_size=32, seed=0)
    ppo.learn(256)
    normalizer = ppo.get_vec_normalize_env()
    assert normalizer is not None and np.abs(normalizer.obs_rms.mean).sum() > 0
    raw = evaluate_lazy_policy(ppo, make_vec_env("CartPole-v1", n_envs=1, seed=5), n_eval_episodes=2, count_flops=False)
    by_hand = VecNormalize(make_vec_env("CartPole-v1", n_envs=1, seed=5), training=False, norm_reward=False)
    by_hand.obs_rms = normalizer.obs_rms
    wrapped = evaluate_lazy_policy(ppo, by_hand, n_eval_episodes=2, count_flops=False, return_episode_rewards=True)
    assert raw["mean_reward"] == wrapped["mean_reward"] and raw["steps"] == wrapped["steps"]
    # the model's statistics are copied, not shared: the evaluation does not update them
    before = normalizer.obs_rms.count
    evaluate_lazy_policy(ppo, make_vec_env("CartPole-v1", n_envs=1, seed=5), n_eval_episodes=1, count_flops=False)
    assert normalizer.obs_rms.count == before


def test_converted_batch_never_exceeds_the_converted_rollout():
    # rl-zoo's CartPole PPO: 8 envs x 32 steps in one mini-batch of 256; at eps 0.8: 8 x 6 decisions, batch 48
    ppo = PPO("MlpPolicy", make_vec_env("CartPole-v1", n_envs=8), n_steps=32, batch_size=256, seed=0)
    lazy = LazyPPO.from_ppo(ppo, "CartPole-v1", max_skip=9, target_skip_ratio=0.8)
    assert (lazy.n_steps, lazy.batch_size) == (6, 6)  # one env given as an id
    lazy_env = make_lazy_vec_env("CartPole-v1", n_envs=8, max_skip=9, gamma=ppo.gamma)
    lazy = LazyPPO.from_ppo(ppo, lazy_env, max_skip=9, target_skip_ratio=0.8)
    assert (lazy.n_steps, lazy.batch_size) == (6, 48)
    lazy = LazyPPO.from_ppo(ppo, "CartPole-v1", max_skip=9, target_skip_ratio=0.8, batch_size=4)
    assert lazy.batch_size == 4
    # the constructor's defaults: SB3 PPO's 2048 / 64 converted
    model = LazyPPO("MlpPolicy", "CartPole-v1", max_skip=9, target_skip_ratio=0.5)
    assert (model.n_steps, model.batch_size) == (1024, 32)
    assert (LazyPPO("MlpPolicy", "CartPole-v1").n_steps, LazyPPO("MlpPolicy", "CartPole-v1").batch_size) == (2048, 64)
