"""Single-agent action masks with skipping (issue 16): wrapper, training, predict, from_ppo, deployment."""

from typing import Any

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from sb3_contrib import MaskablePPO
from sb3_contrib.common.envs import (
    InvalidActionEnvDiscrete,
    InvalidActionEnvMultiBinary,
    InvalidActionEnvMultiDiscrete,
)
from sb3_contrib.common.maskable.callbacks import MaskableEvalCallback
from sb3_contrib.common.maskable.utils import get_action_masks
from sb3_contrib.common.wrappers import ActionMasker
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_lazyact import LazyActWrapper, LazyPPO, LazyRunner, evaluate_lazy_policy, make_lazy_vec_env
from sb3_lazyact.common.deploy import DeterministicLazyActor
from sb3_lazyact.common.masks import is_action_allowed

from .envs import CountingEnv, InvalidActionReachedEnv, RaiseOnInvalidAction, RotatingMaskEnv

GAMMA = 0.9
SMALL_PPO: dict[str, Any] = dict(n_steps=32, batch_size=32, n_epochs=2, seed=0)


def invalid_discrete() -> RaiseOnInvalidAction:
    return RaiseOnInvalidAction(InvalidActionEnvDiscrete(dim=8, ep_length=20, n_invalid_actions=6))


def invalid_multi_discrete() -> RaiseOnInvalidAction:
    return RaiseOnInvalidAction(InvalidActionEnvMultiDiscrete(dims=[3, 4], ep_length=20, n_invalid_actions=4))


def always_skip(model: LazyPPO) -> LazyPPO:
    # Make the skip head pick k = K always, so that repeats run into mask changes
    with th.no_grad():
        model.policy.skip_net.weight.zero_()
        model.policy.skip_net.bias.fill_(-10.0)
        model.policy.skip_net.bias[-1] = 10.0
    return model


class InfoRecorder(BaseCallback):
    """Keeps the infos of every training decision."""

    def __init__(self) -> None:
        super().__init__()
        self.infos: list[dict[str, Any]] = []

    def _on_step(self) -> bool:
        self.infos.extend(self.locals["infos"])
        return True


def invalid_multi_binary() -> RaiseOnInvalidAction:
    return RaiseOnInvalidAction(InvalidActionEnvMultiBinary(dims=4, ep_length=20, n_invalid_actions=2))


# ---------------------------------------------------------------- wrapper
def test_wrapper_stops_a_repeat_when_the_mask_rules_the_action_out():
    env = LazyActWrapper(RotatingMaskEnv(), max_skip=9, gamma=GAMMA)
    env.reset()
    # action 2 is allowed at t = 0..3 and ruled out at t = 4: 4 of the 10 planned steps run
    obs, reward, _, _, info = env.step((9, 2))
    assert info["lazyact"]["steps"] == 4 and info["lazyact"]["stop"] == "action_masked"
    assert info["lazyact"]["skip"] == 9
    assert reward == pytest.approx(sum(GAMMA**i for i in range(4)))
    assert env.unwrapped.actions == [2, 2, 2, 2]
    assert np.argmax(obs) == 4  # the policy decides again at the state where the action became invalid
    _, _, _, _, info = env.step((1, 0))  # 0 is allowed at t = 4, 5: the full repeat of 2 steps runs
    assert info["lazyact"]["steps"] == 2 and info["lazyact"]["stop"] == "repeat_done"


def test_wrapper_reads_masks_from_an_action_masker_inside_it():
    def mask_fn(env: Any) -> np.ndarray:
        return np.array([True, env.unwrapped.t < 2])  # action 1 allowed for the first two steps only

    env = LazyActWrapper(Monitor(ActionMasker(CountingEnv(), mask_fn)), max_skip=5, gamma=GAMMA)
    env.reset()
    _, _, _, _, info = env.step((5, 1))
    assert info["lazyact"]["steps"] == 2 and info["lazyact"]["stop"] == "action_masked"
    assert env.unwrapped.actions == [1, 1]
    assert env.get_wrapper_attr("action_masks")().tolist() == [True, False]


def test_wrapper_without_masks_is_unchanged():
    env = LazyActWrapper(CountingEnv(), max_skip=3, gamma=GAMMA)
    env.reset()
    _, _, _, _, info = env.step((3, 1))
    assert info["lazyact"]["steps"] == 4 and info["lazyact"]["stop"] == "repeat_done"
    assert not env.uses_action_masks


def test_masks_on_a_box_action_space_are_refused():
    env = ActionMasker(CountingEnv(action_space=spaces.Box(-1, 1, shape=(2,))), lambda env: np.ones(2, dtype=bool))
    with pytest.raises(ValueError, match=r"action_masks\(\).*Box"):
        LazyActWrapper(env, max_skip=2)


def test_action_masker_outside_the_lazy_wrapper_is_refused():
    def make() -> ActionMasker:
        inner = Monitor(CountingEnv(action_space=spaces.Discrete(3)))  # masks only from the ActionMasker outside
        return ActionMasker(LazyActWrapper(inner, max_skip=2, gamma=0.99), lambda env: np.ones(3, dtype=bool))

    with pytest.raises(ValueError, match="ActionMasker outside its LazyActWrapper"):
        LazyPPO("MlpPolicy", DummyVecEnv([make]), max_skip=2, gamma=0.99, **SMALL_PPO)


# ---------------------------------------------------------------- training
@pytest.mark.parametrize("make_env", [invalid_discrete, invalid_multi_discrete, invalid_multi_binary, RotatingMaskEnv])
def test_training_never_sends_an_invalid_action(make_env):
    env = make_lazy_vec_env(make_env, n_envs=2, max_skip=3, gamma=0.99, seed=0)
    model = LazyPPO("MlpPolicy", env, max_skip=3, gamma=0.99, **SMALL_PPO)
    recorder = InfoRecorder()
    model.learn(400, callback=recorder)  # InvalidActionReachedEnv if an invalid action reached an env
    steps = [info["lazyact"]["steps"] for info in recorder.infos]
    assert model.num_decisions == len(recorder.infos)
    assert model.num_timesteps == sum(steps)
    assert model.rollout_buffer.has_action_masks
    # the masked repeats were cut and counted as decisions with the steps actually run
    masked = [info["lazyact"] for info in recorder.infos if info["lazyact"]["stop"] == "action_masked"]
    assert masked and all(stop["steps"] < stop["skip"] + 1 for stop in masked)


def test_rollout_buffer_keeps_the_mask_of_each_decision():
    env = make_lazy_vec_env(invalid_discrete, n_envs=2, max_skip=2, gamma=0.99, seed=0)
    model = LazyPPO("MlpPolicy", env, max_skip=2, gamma=0.99, **SMALL_PPO)
    model.learn(64)
    batch = next(model.rollout_buffer.get(None))
    assert batch.action_masks is not None and batch.action_masks.shape == (64, 8)
    # every stored action is allowed by its stored mask
    inner = batch.actions[:, 1].long()
    assert batch.action_masks[th.arange(64), inner].all()
    with th.no_grad():
        masked = model.policy.evaluate_actions(batch.observations, batch.actions, action_masks=batch.action_masks)
        unmasked = model.policy.evaluate_actions(batch.observations, batch.actions)
    # train() recomputes the log-probabilities under the masks (the rollout's, as the first update sees them; the
    # policy has been updated since, so they match only approximately)
    old_action_log_prob = batch.old_log_prob - batch.old_skip_log_prob
    assert th.mean(th.abs(masked[3] - old_action_log_prob)) < th.mean(th.abs(unmasked[3] - old_action_log_prob))
    assert (masked[3] > unmasked[3]).all()  # mass of 6 of 8 actions removed


# ---------------------------------------------------------------- predict
def test_predict_with_masks_picks_allowed_actions_only():
    env = make_lazy_vec_env(invalid_multi_discrete, n_envs=1, max_skip=2, gamma=0.99, seed=0)
    # a skip target above 0, so that the skip head starts spread over k
    model = LazyPPO("MlpPolicy", env, max_skip=2, gamma=0.99, target_skip_ratio=0.5, **SMALL_PPO)
    obs = env.reset()
    masks = get_action_masks(env)
    inner_space = spaces.MultiDiscrete([3, 4])
    for _ in range(50):
        action, _ = model.predict(obs, action_masks=masks)
        assert is_action_allowed(masks[0], action[0][1:], inner_space)
    skips = {int(model.predict(obs, action_masks=masks)[0][0][0]) for _ in range(100)}
    assert len(skips) > 1  # the skip head is not masked


def test_predict_refuses_masks_of_the_wrong_shape():
    env = make_lazy_vec_env(invalid_discrete, n_envs=1, max_skip=2, gamma=0.99, seed=0)
    model = LazyPPO("MlpPolicy", env, max_skip=2, gamma=0.99, **SMALL_PPO)
    obs = env.reset()
    with pytest.raises(ValueError, match=r"action_masks must hold 8 booleans.*shape \(1, 8\).*got shape \(1, 9\)"):
        model.predict(obs, action_masks=np.ones((1, 9), dtype=bool))
    with pytest.raises(ValueError, match="action_masks must be booleans"):
        model.predict(obs, action_masks=np.full((1, 8), 0.5))


def test_predict_refuses_masks_for_a_box_action():
    model = LazyPPO("MlpPolicy", CountingEnv(action_space=spaces.Box(-1, 1, shape=(2,))), max_skip=2, **SMALL_PPO)
    with pytest.raises(ValueError, match=r"action masks apply to Discrete, MultiDiscrete and MultiBinary.*Box"):
        model.predict(np.zeros(1, dtype=np.float32), action_masks=np.ones(2, dtype=bool))


# ---------------------------------------------------------------- from_ppo
@pytest.mark.parametrize("from_path", [False, True])
def test_from_maskable_ppo_acts_as_the_maskable_ppo(tmp_path, from_path):
    maskable = MaskablePPO("MlpPolicy", DummyVecEnv([invalid_discrete]), n_steps=64, batch_size=32, seed=0).learn(128)
    source: Any = maskable
    if from_path:
        maskable.save(tmp_path / "maskable")
        source = tmp_path / "maskable.zip"
    lazy = LazyPPO.from_ppo(source, env=invalid_discrete(), max_skip=3)
    env = DummyVecEnv([invalid_discrete])
    obs = env.reset()
    for _ in range(30):
        masks = get_action_masks(env)
        expected, _ = maskable.predict(obs, action_masks=masks, deterministic=True)
        action, _ = lazy.predict(obs, action_masks=masks, deterministic=True)
        assert action[0][0] == 0 and action[0][1] == expected[0]
        obs, _, _, _ = env.step(expected)
    # same masked action distribution at k = 0
    obs_tensor = lazy.policy.obs_to_tensor(obs)[0]
    masks = get_action_masks(env)
    lazy_probs = lazy.policy.get_distribution(obs_tensor, masks).action_distribution(th.zeros(1, dtype=th.long))
    maskable_probs = maskable.policy.get_distribution(obs_tensor, action_masks=masks)
    assert th.allclose(lazy_probs.distribution.probs, maskable_probs.distribution.probs, atol=1e-6)


def test_from_ppo_refuses_another_algorithm():
    with pytest.raises(TypeError, match="PPO or an sb3_contrib MaskablePPO"):
        LazyPPO.from_ppo(object(), env=invalid_discrete())  # type: ignore[arg-type]


# ---------------------------------------------------------------- deployment
@pytest.mark.parametrize("use_actor_module", [True, False])
def test_deployment_cuts_repeats_and_counts_forced_decisions(use_actor_module):
    model = always_skip(LazyPPO("MlpPolicy", RotatingMaskEnv(), max_skip=9, **SMALL_PPO))
    result = evaluate_lazy_policy(
        model, RotatingMaskEnv(length=30), n_eval_episodes=2, count_flops=False, use_actor_module=use_actor_module
    )  # InvalidActionReachedEnv if an invalid action reached the env
    assert result["acting_path"] == ("actor_module" if use_actor_module else "predict")
    assert result["action_masks"] and result["forced_decisions"] > 0
    assert result["steps"] == 60
    # with k = 9 always and every action ruled out within 4 steps, each queue is cut by the mask before it runs
    # out: the only decisions not forced are the two at the episode starts, and every forced one is an inference
    assert result["inferences"] - result["forced_decisions"] == 2
    assert result["inferences"] >= 2 * 30 // 4
    assert result["skip_ratio"] == pytest.approx(1 - result["inferences"] / 60)


@pytest.mark.parametrize("make_env", [invalid_discrete, invalid_multi_discrete, invalid_multi_binary])
def test_deployment_on_sb3_contrib_invalid_action_envs(make_env):
    env = make_lazy_vec_env(make_env, n_envs=1, max_skip=3, gamma=0.99, seed=0)
    model = always_skip(LazyPPO("MlpPolicy", env, max_skip=3, gamma=0.99, **SMALL_PPO))
    result = evaluate_lazy_policy(model, make_env(), n_eval_episodes=2, count_flops=False)
    assert result["steps"] == 40 and result["forced_decisions"] > 0
    assert result["inferences"] >= result["forced_decisions"] + 2  # each episode starts with an unforced decision


def test_runner_clears_a_queue_the_mask_rules_out():
    model = always_skip(LazyPPO("MlpPolicy", RotatingMaskEnv(), max_skip=9, **SMALL_PPO))
    runner = LazyRunner(model, n_envs=1)
    obs = np.eye(6, dtype=np.float32)[[0]]
    first = runner.act(obs, action_masks=np.array([[False, True, True]]))
    assert first[0][0] in (1, 2) and runner.queue_lengths() == [9]
    masks = np.ones((1, 3), dtype=bool)
    masks[0, int(first[0][0])] = False
    second = runner.act(obs, action_masks=masks)
    assert second[0][0] != first[0][0]
    assert runner.forced_decisions == 1 and runner.inferences == 2
    with pytest.raises(ValueError, match=r"action_masks must hold 3 booleans"):
        runner.act(obs, action_masks=np.ones((2, 3), dtype=bool))


def test_actor_module_takes_masks_like_predict():
    env = make_lazy_vec_env(invalid_multi_discrete, n_envs=1, max_skip=2, gamma=0.99, seed=0)
    model = LazyPPO("MlpPolicy", env, max_skip=2, gamma=0.99, **SMALL_PPO)
    actor = DeterministicLazyActor(model.policy)
    rng = np.random.default_rng(0)
    observations = th.as_tensor(rng.integers(0, 3, size=(64, 2)))
    masks = rng.random((64, 7)) < 0.6
    masks[:, [0, 3]] = True  # one allowed choice per component
    skip, action = actor(observations, th.as_tensor(masks))
    expected, _ = model.predict(observations.numpy(), action_masks=masks, deterministic=True)
    assert (skip.numpy() == expected[:, 0]).all() and (action.numpy() == expected[:, 1:]).all()


# ---------------------------------------------------------------- evaluation callback
def test_maskable_eval_callback_evaluates_a_lazy_ppo():
    env = make_lazy_vec_env(RotatingMaskEnv, n_envs=1, max_skip=9, gamma=0.99, seed=0)
    model = always_skip(LazyPPO("MlpPolicy", env, max_skip=9, gamma=0.99, **SMALL_PPO))
    eval_env = DummyVecEnv([lambda: Monitor(RotatingMaskEnv(length=20))])  # wrapped for LazyAct by LazyPPO
    callback = MaskableEvalCallback(eval_env, n_eval_episodes=2, eval_freq=16)
    model.learn(64, callback=callback)  # InvalidActionReachedEnv if an invalid action reached the eval env
    assert callback.last_mean_reward == pytest.approx(20.0)


def test_the_test_env_raises_on_an_invalid_action():
    env = RotatingMaskEnv()
    env.reset()
    with pytest.raises(InvalidActionReachedEnv):
        env.step(0)
