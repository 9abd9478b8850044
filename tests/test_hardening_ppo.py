"""Regression tests for the LazyPPO items of the hardening issue: each failed on the code before its fix."""

import json
import zipfile
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import DQN, PPO
from stable_baselines3.common.callbacks import CallbackList, EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor, VecNormalize

from sb3_lazyact import LagrangianCallback, LazyActWrapper, LazyPPO, make_lazy_vec_env

from .envs import CountingEnv, ImageEnv

SMALL = dict(n_steps=32, batch_size=32, n_epochs=2)


# ---------------------------------------------------------------- cost at truncation (bug 1)
def _costs_of_one_rollout(cost_horizon: str) -> np.ndarray:
    env = gym.wrappers.TimeLimit(CountingEnv(), max_episode_steps=3)
    model = LazyPPO("MlpPolicy", env, max_skip=0, n_steps=6, batch_size=6, n_epochs=1, cost_horizon=cost_horizon, seed=0)
    with th.no_grad():  # C(s) = 5 everywhere
        model.policy.cost_value_net.weight.zero_()
        model.policy.cost_value_net.bias.fill_(5.0)
    model.learn(6)
    return model.rollout_buffer.costs.flatten()


def test_myopic_cost_is_not_bootstrapped_at_truncation():
    # max_skip=0 and eps=0: each decision's own ratio cost is 1 - n = 0; a myopic critic adds nothing to it
    np.testing.assert_allclose(_costs_of_one_rollout("myopic"), np.zeros(6), atol=1e-6)


def test_discounted_cost_is_bootstrapped_with_gamma_n_at_truncation():
    np.testing.assert_allclose(_costs_of_one_rollout("discounted"), [0, 0, 4.95, 0, 0, 4.95], atol=1e-5)


# ---------------------------------------------------------------- constant cost with the myopic horizon (bug 2)
def test_constant_cost_with_the_myopic_horizon_is_refused():
    with pytest.raises(ValueError, match=r"cost_type='constant' with cost_horizon='myopic'.*cost_horizon='discounted'"):
        LazyPPO("MlpPolicy", "CartPole-v1", cost_type="constant")
    model = LazyPPO("MlpPolicy", "CartPole-v1", cost_type="constant", cost_horizon="discounted")
    assert (model.cost_type, model.cost_horizon) == ("constant", "discounted")


# ---------------------------------------------------------------- load with a channel-last image env (bug 5)
def test_load_with_a_channel_last_image_env_like_ppo_load(tmp_path):
    model = LazyPPO("CnnPolicy", ImageEnv(), max_skip=2, n_steps=8, batch_size=8, n_epochs=1, seed=0)
    model.save(tmp_path / "lazy")
    loaded = LazyPPO.load(tmp_path / "lazy", env=ImageEnv())
    assert loaded.observation_space == model.observation_space
    loaded.learn(16)  # the env works for training too


# ---------------------------------------------------------------- from_ppo's units and VecNormalize
def test_from_ppo_converts_primitive_n_steps_to_decisions():
    ppo = PPO("MlpPolicy", "CartPole-v1", n_steps=64, batch_size=32)
    model = LazyPPO.from_ppo(ppo, env="CartPole-v1", max_skip=9, target_skip_ratio=0.75)
    assert (model.n_steps, model.batch_size) == (16, 8)  # 64 primitive steps at 4 per decision, 4 mini-batches
    unconstrained = LazyPPO.from_ppo(ppo, env="CartPole-v1", max_skip=9)
    assert (unconstrained.n_steps, unconstrained.batch_size) == (64, 32)
    assert LazyPPO.from_ppo(ppo, env="CartPole-v1", target_skip_ratio=0.75, n_steps=5, batch_size=5).n_steps == 5


def test_from_ppo_keeps_the_vec_normalize_observation_statistics():
    ppo_env = VecNormalize(make_vec_env("CartPole-v1", n_envs=2, seed=0), norm_obs=True, norm_reward=True)
    ppo = PPO("MlpPolicy", ppo_env, n_steps=64, batch_size=64, n_epochs=1, seed=0).learn(256)
    model = LazyPPO.from_ppo(ppo, env="CartPole-v1", max_skip=3)
    normalizer = model.get_vec_normalize_env()
    assert normalizer is not None and normalizer.norm_obs and not normalizer.norm_reward
    np.testing.assert_array_equal(normalizer.obs_rms.mean, ppo_env.obs_rms.mean)
    assert normalizer.obs_rms is not ppo_env.obs_rms
    raw = np.array([[0.1, 0.5, -0.05, -0.4], [-0.2, -0.3, 0.04, 0.2]], dtype=np.float32)
    ppo_actions, _ = ppo.predict(ppo_env.normalize_obs(raw), deterministic=True)
    lazy_actions, _ = model.predict(normalizer.normalize_obs(raw), deterministic=True)
    np.testing.assert_array_equal(lazy_actions[:, 1], ppo_actions)
    # a lazy VecNormalize given by the user gets the PPO's statistics
    own = VecNormalize(make_lazy_vec_env("CartPole-v1", n_envs=1, max_skip=3, gamma=ppo.gamma), norm_reward=False)
    model = LazyPPO.from_ppo(ppo, env=own, max_skip=3)
    np.testing.assert_array_equal(model.get_vec_normalize_env().obs_rms.var, ppo_env.obs_rms.var)


# ---------------------------------------------------------------- the multiplier passed again in callback=
def test_the_models_own_multiplier_in_callback_is_not_run_twice():
    # the paper's rule (not per rollout) with an interval never reached: no adjustment empties the window
    model = LazyPPO(
        "MlpPolicy", "CartPole-v1", max_skip=3, alpha_update_interval=10**6, alpha_per_rollout=False, seed=0, **SMALL
    )
    model.learn(300, callback=[model.lagrangian_callback])
    assert model.lagrangian_callback.window_decisions == model.num_decisions
    first = model.num_decisions
    model.learn(300, callback=CallbackList([model.lagrangian_callback]))  # counters restart, the window goes on
    assert model.lagrangian_callback.window_decisions == first + model.num_decisions


def test_another_lagrangian_callback_in_callback_is_refused():
    model = LazyPPO("MlpPolicy", "CartPole-v1", max_skip=3, **SMALL)
    with pytest.raises(ValueError, match=r"LagrangianCallback that is not the model's own multiplier"):
        model.learn(100, callback=LagrangianCallback(0.3))


# ---------------------------------------------------------------- bad constructor inputs
@pytest.mark.parametrize(
    "kwargs, pattern",
    [
        (dict(n_epochs=0), r"n_epochs must be an int >= 1.*got 0"),
        (dict(alpha_lr=float("inf")), r"alpha_lr must be a finite float >= 0.*got inf"),
        (dict(initial_alpha=float("inf")), r"initial_alpha must be a finite float >= 0.*got inf"),
        (dict(alpha_kp=float("nan")), r"alpha_kp must be a finite float >= 0.*got nan"),
        (dict(cost_vf_coef=float("nan")), r"cost_vf_coef must be a finite float >= 0.*got nan"),
        (dict(ent_coef=-0.1), r"ent_coef must be a finite float >= 0.*got -0.1"),
        (dict(skip_ent_coef=float("inf")), r"skip_ent_coef must be a finite float .*or a schedule.*got inf"),
        (dict(learning_rate=float("nan")), r"learning_rate must be a finite float >= 0.*got nan"),
        (dict(clip_range=float("inf")), r"clip_range must be a finite float > 0"),
        (dict(max_grad_norm=0), r"max_grad_norm must be a finite float > 0"),
        (dict(gae_lambda=1.5), r"gae_lambda must be a float in \[0, 1\], got 1.5"),
        (dict(target_kl=-1.0), r"target_kl must be a finite float > 0"),
        (dict(batch_size=1), r"batch_size must be an int >= 2 .*normalize_advantage=False.*got 1"),
    ],
)
def test_bad_constructor_inputs_name_the_parameter(kwargs, pattern):
    with pytest.raises(ValueError, match=pattern):
        LazyPPO("MlpPolicy", "CartPole-v1", **kwargs)


def test_env_none_says_what_env_is():
    with pytest.raises(ValueError, match=r"env must be an env id, a gymnasium.Env or a LazyAct VecEnv, got None"):
        LazyPPO("MlpPolicy", None)


def test_batch_size_one_without_advantage_normalisation_is_accepted_as_in_ppo():
    model = LazyPPO("MlpPolicy", "CartPole-v1", max_skip=2, n_steps=4, batch_size=1, n_epochs=1, normalize_advantage=False)
    model.learn(8)
    # one gradient step per decision: 4 per rollout of 4 decisions, one epoch
    assert model._n_updates >= 1 and model._n_gradient_steps == 4 * model._n_updates


# ---------------------------------------------------------------- damaged and foreign files
def _saved_lazy_model(tmp_path) -> str:
    path = str(tmp_path / "lazy.zip")
    LazyPPO("MlpPolicy", "CartPole-v1", max_skip=2, **SMALL).save(path)
    return path


def test_load_of_a_truncated_zip_says_it_is_damaged(tmp_path):
    with open(_saved_lazy_model(tmp_path), "rb") as file:
        content = file.read()
    truncated = tmp_path / "truncated.zip"
    truncated.write_bytes(content[: len(content) // 2])
    with pytest.raises(ValueError, match=rf"{truncated} is damaged or not an SB3 model zip"):
        LazyPPO.load(truncated)


def test_load_of_a_zip_with_cut_data_says_it_is_damaged(tmp_path):
    with zipfile.ZipFile(_saved_lazy_model(tmp_path)) as archive:
        entries = {name: archive.read(name) for name in archive.namelist()}
    entries["data"] = entries["data"][:100]
    cut = tmp_path / "cut.zip"
    with zipfile.ZipFile(cut, "w") as archive:
        for name, value in entries.items():
            archive.writestr(name, value)
    with pytest.raises(ValueError, match=rf"{cut} is damaged.*{json.JSONDecodeError.__name__}"):
        LazyPPO.load(cut)
    with pytest.raises(FileNotFoundError):
        LazyPPO.load(tmp_path / "missing.zip")


def test_from_ppo_of_a_dqn_or_a_lazy_zip_says_what_the_file_is(tmp_path):
    DQN("MlpPolicy", "CartPole-v1").save(tmp_path / "dqn.zip")
    with pytest.raises(ValueError, match=r"dqn.zip is not a stable_baselines3 PPO model \(its policy is DQNPolicy\)"):
        LazyPPO.from_ppo(str(tmp_path / "dqn.zip"), env="CartPole-v1")
    lazy = _saved_lazy_model(tmp_path)
    with pytest.raises(ValueError, match=r"lazy.zip is already a LazyPPO model: load it with LazyPPO.load"):
        LazyPPO.from_ppo(lazy, env="CartPole-v1")


# ---------------------------------------------------------------- EvalCallback with a raw env
@pytest.mark.parametrize("env_id", ["CartPole-v1", "Pendulum-v1"])
def test_eval_callback_given_a_raw_env_is_wrapped_for_lazyact(env_id):
    model = LazyPPO("MlpPolicy", env_id, max_skip=2, seed=0, **SMALL)
    callback = EvalCallback(gym.make(env_id), eval_freq=32, n_eval_episodes=1, verbose=0)
    model.learn(64, callback=callback)
    assert all(callback.eval_env.env_is_wrapped(LazyActWrapper))
    assert callback.eval_env.get_attr("max_skip") == [2]
    assert np.isfinite(callback.last_mean_reward)


def test_eval_callback_with_a_plain_vec_env_it_cannot_wrap_is_refused():
    model = LazyPPO("MlpPolicy", "CartPole-v1", max_skip=2, **SMALL)
    callback = EvalCallback(VecMonitor(make_vec_env("CartPole-v1")), eval_freq=32)
    with pytest.raises(ValueError, match=r"EvalCallback's eval_env: env is a VecMonitor whose envs are not all"):
        model.learn(64, callback=callback)


# ---------------------------------------------------------------- Monitor placement
def test_a_monitor_outside_the_wrapper_is_refused():
    env = DummyVecEnv([lambda: Monitor(LazyActWrapper(gym.make("CartPole-v1"), max_skip=2, gamma=0.99))])
    with pytest.raises(ValueError, match=r"Monitor outside its LazyActWrapper.*LazyActWrapper\(Monitor\("):
        LazyPPO("MlpPolicy", env, max_skip=2)


def test_a_lazy_vec_env_without_a_monitor_warns_as_sb3_does():
    env = DummyVecEnv([lambda: LazyActWrapper(gym.make("CartPole-v1"), max_skip=2, gamma=0.99)])
    with pytest.warns(UserWarning, match=r"no Monitor inside its LazyActWrapper"):
        LazyPPO("MlpPolicy", env, max_skip=2)


# ---------------------------------------------------------------- NaN / inf from the env in training
class NonFiniteEnv(gym.Env):
    """CartPole-like spaces; the observation (or reward) turns NaN / inf at step ``bad_at``."""

    def __init__(self, what: str, bad_at: int = 5) -> None:
        super().__init__()
        self.observation_space = spaces.Box(-10.0, 10.0, shape=(2,), dtype=np.float32)
        self.action_space = spaces.Discrete(2)
        self.what, self.bad_at, self.t = what, bad_at, 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(2, dtype=np.float32), {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        self.t += 1
        obs = np.zeros(2, dtype=np.float32)
        reward = 1.0
        if self.t >= self.bad_at:
            if self.what == "observation":
                obs[0] = np.nan
            else:
                reward = float("inf")
        return obs, reward, False, self.t >= 50, {}


@pytest.mark.parametrize("what", ["observation", "reward"])
def test_non_finite_observations_or_rewards_point_at_vec_check_nan(what):
    model = LazyPPO("MlpPolicy", NonFiniteEnv(what), max_skip=0, **SMALL)
    with pytest.raises(ValueError, match=rf"non-finite {what} \(NaN or inf\).*VecCheckNan"):
        model.learn(64)
