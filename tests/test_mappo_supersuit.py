"""LazyMAPPO on the SuperSuit pipeline: each preprocessing wrapper, the two SuperSuit 3.11 faults and SuperSuit's
vectorised env as input."""

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
import supersuit as ss
import torch as th

from sb3_lazyact import LazyMAPPO
from sb3_lazyact.mappo import supersuit_compat
from tests.envs import HeterogeneousParallelEnv, ImageParallelEnv
from tests.test_mappo import GAMMA, TargetMatchEnv, force_skip

TRAIN = dict(n_envs=2, max_skip=2, n_steps=4, batch_size=16, n_epochs=1, seed=0)


def image_env() -> ImageParallelEnv:
    return ImageParallelEnv(n_agents=2, size=40, channels=3, max_cycles=8)


IMAGE_PIPELINES: dict[str, tuple[Callable[[], Any], tuple[int, ...], dict[str, Any]]] = {
    # name: (env_fn, the actor's input shape, policy_kwargs)
    "color_reduction_v0": (lambda: ss.color_reduction_v0(image_env(), mode="full"), (1, 40, 40), {}),
    "resize_v1": (lambda: ss.resize_v1(image_env(), 36, 36), (3, 36, 36), {}),
    "frame_stack_v1": (lambda: ss.frame_stack_v1(ss.color_reduction_v0(image_env(), mode="B"), 3), (3, 40, 40), {}),
    "dtype_v0+normalize_obs_v0": (
        lambda: ss.normalize_obs_v0(ss.dtype_v0(image_env(), np.float32), env_min=0.0, env_max=1.0),
        (3, 40, 40),
        dict(normalize_images=False, features_extractor_kwargs=dict(normalized_image=True)),
    ),
}


@pytest.mark.parametrize("name", list(IMAGE_PIPELINES))
def test_cnn_policy_trains_on_supersuit_image_preprocessing(name):
    env_fn, shape, policy_kwargs = IMAGE_PIPELINES[name]
    model = LazyMAPPO("CnnPolicy", env_fn, policy_kwargs=policy_kwargs, **TRAIN)
    assert model.observation_space.shape == shape
    model.learn(30)
    observations = model.rollout_buffer.data["observations"]
    assert observations.shape[1:] == shape
    raw = env_fn()
    raw_obs, _ = raw.reset(seed=0)
    np.testing.assert_array_equal(model.env.actor_obs(raw_obs["agent_0"]).shape, shape)
    if name == "frame_stack_v1":
        # the stack's oldest frames are blank at the start of an episode and filled later
        assert observations[:, 0].max() > 0 and observations[:, 0].min() == 0
    if name == "dtype_v0+normalize_obs_v0":
        assert observations.dtype == np.float32 and observations.min() >= 0.0 and observations.max() <= 1.0
        assert observations.max() > 0.9


def test_padding_wrappers_make_heterogeneous_agents_trainable():
    with pytest.raises(ValueError, match=r"agent_0 has Box.*agent_1: Box.*pad_observations_v0"):
        LazyMAPPO("MlpPolicy", HeterogeneousParallelEnv, **TRAIN)
    with pytest.raises(ValueError, match=r"Discrete\(4\).*pad_action_space_v0"):
        LazyMAPPO("MlpPolicy", lambda: ss.pad_observations_v0(HeterogeneousParallelEnv()), **TRAIN)
    model = LazyMAPPO("MlpPolicy", lambda: ss.pad_action_space_v0(ss.pad_observations_v0(HeterogeneousParallelEnv())), **TRAIN)
    assert model.observation_space.shape == (5,)
    model.learn(40)  # HeterogeneousParallelEnv raises on an action outside an agent's own space
    assert len(model.ep_info_buffer) > 0 and model.ep_info_buffer[0]["l"] == 8


def dying_env(max_steps: int = 10) -> TargetMatchEnv:
    return TargetMatchEnv(die_agent="agent_2", die_step=4, max_steps=max_steps)


def bootstrapped_model(env_fn: Callable[[], Any], **kwargs: Any) -> LazyMAPPO:
    params = dict(n_envs=1, max_skip=2, n_steps=20, batch_size=8, n_epochs=1, gamma=GAMMA, seed=0, normalize_value=False)
    params.update(kwargs)
    model = LazyMAPPO("MlpPolicy", env_fn, **params)
    force_skip(model, 0)
    with th.no_grad():
        model.policy.value_net.weight.zero_()
        model.policy.value_net.bias.fill_(5.0)
    return model


def test_black_death_keeps_dead_agents_until_the_episode_is_truncated_and_bootstraps_it():
    # SuperSuit 3.11's own wrapper: the episode truncated at step 10 runs a phantom 11th step and ends "terminated"
    raw = ss.black_death_v3(dying_env())
    assert type(raw).__name__ == "black_death_par"
    raw.reset(seed=0)
    for _ in range(10):
        _, _, terminations, truncations, _ = raw.step(dict.fromkeys(raw.agents, 0))
    assert raw.agents and not any(truncations.values())
    _, _, terminations, truncations, _ = raw.step(dict.fromkeys(raw.agents, 0))
    assert all(terminations.values()) and all(truncations.values()) and not raw.agents
    # in LazyMAPPO (fixed in one place, supersuit_compat): agent_2 stays, with zero observations, until step 10, where
    # the live agents are truncated (their last decision bootstrapped with gamma * V) and agent_2 ends terminated
    model = bootstrapped_model(lambda: ss.black_death_v3(dying_env()))
    assert type(model.env.envs[0]).__name__ == "FixedBlackDeath"
    model.collect_rollouts()
    data = model.rollout_buffer.data
    assert model.ep_info_buffer[0]["l"] == 10
    dead = data["agent_indices"] == 2
    assert data["start_times"][dead][:10].tolist() == list(range(10))
    assert not data["dones"][dead][:9].any()
    # black death: its last real observation at step 4, zeros after it
    assert data["observations"][dead][4].any()
    np.testing.assert_array_equal(data["observations"][dead][5:10], 0.0)
    last = (data["start_times"] == 9) & data["dones"]
    assert last.sum() == 3
    for row in np.flatnonzero(last):
        agent = int(data["agent_indices"][row])
        action = int(data["actions"][row][1])
        if agent == 2:
            assert data["rewards"][row] == 0.0  # dead since step 4: zero reward, nothing to bootstrap
        else:
            reward = 0.9 + (1.0 + agent / 10.0) * (action == 0)
            assert data["rewards"][row] == pytest.approx(reward + GAMMA * 5.0, rel=1e-5), agent


def test_the_black_death_fix_is_what_ends_the_episode(monkeypatch):
    # without the fix the first episode lasts 11 steps and its end is not bootstrapped
    monkeypatch.setattr("sb3_lazyact.mappo.vec_env.fix_supersuit_faults", lambda env: env)
    model = bootstrapped_model(lambda: ss.black_death_v3(dying_env()))
    model.collect_rollouts()
    assert model.ep_info_buffer[0]["l"] == 11
    data = model.rollout_buffer.data
    ends = data["dones"] & (data["start_times"] == 10)
    assert ends.sum() == 3 and (data["rewards"][ends] < GAMMA * 5.0).all()


def supersuit_vec_env(n_copies: int, num_cpus: int = 0, base_class: str = "stable_baselines3") -> Any:
    markov = ss.pettingzoo_env_to_vec_env_v1(TargetMatchEnv(die_agent=None, max_steps=4))
    return ss.concat_vec_envs_v1(markov, n_copies, num_cpus=num_cpus, base_class=base_class)


def test_supersuit_vec_env_loses_truncation_and_lazy_mappo_takes_it_apart():
    # SuperSuit 3.11's SB3 vec env: the truncation at step 4 arrives as a plain done, with no TimeLimit.truncated
    vec_env = supersuit_vec_env(2)
    vec_env.reset()
    for _ in range(4):
        _, _, dones, infos = vec_env.step(np.zeros(vec_env.num_envs, dtype=np.int64))
    assert dones.all() and not any("TimeLimit.truncated" in info for info in infos)
    # given to LazyMAPPO, its two copies (3 agents each) are stepped directly and the truncation is bootstrapped
    model = bootstrapped_model(supersuit_vec_env(2), n_envs=2, n_steps=4)
    assert model.env.n_envs == 2 and model.env.n_agents == 3
    model.collect_rollouts()
    data = model.rollout_buffer.data
    ends = data["dones"] & (data["start_times"] == 3)
    assert ends.sum() == 2 * 3
    for row in np.flatnonzero(ends):
        agent, action = int(data["agent_indices"][row]), int(data["actions"][row][1])
        reward = 0.3 + (1.0 + agent / 10.0) * (action == 1)
        assert data["rewards"][row] == pytest.approx(reward + GAMMA * 5.0, rel=1e-5)
    # the gymnasium base class works the same way
    assert LazyMAPPO("MlpPolicy", supersuit_vec_env(2, base_class="gymnasium"), **TRAIN).env.n_envs == 2
    # no new copy of an instance can be made to play evaluation episodes in: the multiplier measures the deployed
    # skip lengths at the training decision states, and asking for evaluation episodes says what to pass
    assert model.lagrangian_callback.measure == "deployed"
    with pytest.raises(ValueError, match=r"alpha_measure='evaluation'.*SuperSuit vectorised env.*function"):
        LazyMAPPO("MlpPolicy", supersuit_vec_env(2), n_envs=2, alpha_measure="evaluation")


def test_supersuit_vec_envs_that_cannot_be_taken_apart_are_refused_with_what_to_pass():
    with pytest.raises(ValueError, match=r"n_envs=3 but the SuperSuit vectorised env .* holds 2 copies.*n_envs=2"):
        LazyMAPPO("MlpPolicy", supersuit_vec_env(2), n_envs=3)
    with pytest.raises(ValueError, match=r"num_workers=1 cannot be combined .*num_workers=<processes>"):
        LazyMAPPO("MlpPolicy", supersuit_vec_env(2), n_envs=2, num_workers=1)
    worker_vec_env = supersuit_vec_env(2, num_cpus=2)
    try:
        with pytest.raises(ValueError, match=r"worker processes.*env_fn=lambda: .*num_workers=<processes>"):
            LazyMAPPO("MlpPolicy", worker_vec_env, n_envs=2)
    finally:
        worker_vec_env.close()
    with pytest.raises(TypeError, match=r"env_fn returned a SuperSuit vectorised env .*n_envs=<number of copies>"):
        LazyMAPPO("MlpPolicy", lambda: supersuit_vec_env(1), n_envs=1)
    assert supersuit_compat.is_supersuit_vec_env(supersuit_vec_env(1))
    assert not supersuit_compat.is_supersuit_vec_env(TargetMatchEnv())
