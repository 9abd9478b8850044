import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env
from stable_baselines3.common.monitor import Monitor

from sb3_lazyact import LazyActWrapper, make_lazy_env, make_lazy_vec_env
from sb3_lazyact.common.wrappers import composite_action_space

from .envs import CountingEnv

GAMMA = 0.9


def test_reward_steps_and_cost_of_a_full_repeat():
    env = LazyActWrapper(CountingEnv(), max_skip=3, gamma=GAMMA)
    env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step((2, 1))  # 3 primitive steps, rewards 1, 2, 3
    assert obs[0] == 3.0
    assert reward == pytest.approx(1 + GAMMA * 2 + GAMMA**2 * 3)
    assert not terminated and not truncated
    assert info["lazyact"] == {"steps": 3, "skip": 2, "cost": 1.0, "undiscounted_reward": 6.0, "stop": "repeat_done"}
    assert info["t"] == 3  # the inner env's last info is kept
    assert env.unwrapped.actions == [1, 1, 1]


def test_termination_in_the_middle_of_a_repeat():
    env = LazyActWrapper(CountingEnv(terminate_at=2), max_skip=5, gamma=GAMMA)
    env.reset()
    obs, reward, terminated, truncated, info = env.step((5, 0))
    assert terminated and not truncated
    assert info["lazyact"]["steps"] == 2
    assert reward == pytest.approx(1 + GAMMA * 2)
    assert info["lazyact"]["undiscounted_reward"] == 3.0
    assert obs[0] == 2.0


def test_truncation_in_the_middle_of_a_repeat():
    env = LazyActWrapper(gym.wrappers.TimeLimit(CountingEnv(), max_episode_steps=4), max_skip=9, gamma=GAMMA)
    env.reset()
    _, reward, terminated, truncated, info = env.step((2, 0))
    assert info["lazyact"]["steps"] == 3 and not truncated
    _, reward, terminated, truncated, info = env.step((2, 0))
    assert truncated and not terminated
    assert info["lazyact"]["steps"] == 1
    assert reward == pytest.approx(4.0)


def test_zero_skip_is_one_primitive_step():
    env = LazyActWrapper(CountingEnv(), max_skip=0, gamma=GAMMA)
    env.reset()
    _, reward, _, _, info = env.step(np.array([0, 1]))
    assert info["lazyact"]["steps"] == 1 and reward == 1.0


@pytest.mark.parametrize(
    "inner, flat, expected_inner",
    [
        (spaces.Discrete(3), np.array([1, 2]), 2),
        (spaces.Discrete(3, start=-1), np.array([1, 0]), -1),
        (spaces.MultiDiscrete([2, 3]), np.array([1, 1, 2]), np.array([1, 2])),
        (spaces.MultiBinary(3), np.array([1, 1, 0, 1]), np.array([1, 0, 1])),
        (spaces.Box(-1, 1, shape=(2,)), np.array([1.0, 0.5, -0.5], dtype=np.float32), np.array([0.5, -0.5])),
    ],
)
def test_flat_and_tuple_forms_give_the_same_inner_action(inner, flat, expected_inner):
    env = LazyActWrapper(CountingEnv(action_space=inner), max_skip=2, gamma=GAMMA)
    assert env.action_space.shape == (1 + int(np.prod(inner.shape or (1,))),)
    env.reset()
    env.step(flat)
    flat_actions = env.unwrapped.actions
    assert len(flat_actions) == 2
    np.testing.assert_allclose(np.asarray(flat_actions[0]), expected_inner)
    env.reset()
    env.step((1, expected_inner))
    np.testing.assert_allclose(np.asarray(env.unwrapped.actions[0]), expected_inner)


def test_composite_spaces():
    assert composite_action_space(spaces.Discrete(4), 9) == spaces.MultiDiscrete([10, 4])
    assert composite_action_space(spaces.MultiDiscrete([2, 3]), 2) == spaces.MultiDiscrete([3, 2, 3])
    assert composite_action_space(spaces.MultiBinary(2), 1) == spaces.MultiDiscrete([2, 2, 2])
    box = composite_action_space(spaces.Box(-2, 3, shape=(2,)), 4)
    np.testing.assert_array_equal(box.low, [0, -2, -2])
    np.testing.assert_array_equal(box.high, [4, 3, 3])


@pytest.mark.parametrize(
    "inner",
    [spaces.Discrete(3), spaces.MultiDiscrete([2, 3]), spaces.MultiBinary(3), spaces.Box(-1, 1, shape=(2,))],
)
def test_env_checkers_pass(inner):
    env = LazyActWrapper(CountingEnv(action_space=inner), max_skip=3, gamma=GAMMA)
    gym_check_env(env, skip_render_check=True)
    sb3_check_env(env, warn=False)


def test_real_env_checkers_pass():
    # gymnasium's checker re-creates registered envs from their spec, which SB3's Monitor does not support
    gym_check_env(LazyActWrapper(gym.make("CartPole-v1"), max_skip=4), skip_render_check=True)
    sb3_check_env(make_lazy_env("CartPole-v1", max_skip=4, gamma=0.99), warn=False)


@pytest.mark.parametrize("max_skip, error", [(-1, ValueError), (1.5, TypeError), ("3", TypeError), (True, TypeError)])
def test_bad_max_skip(max_skip, error):
    with pytest.raises(error, match="max_skip"):
        LazyActWrapper(CountingEnv(), max_skip=max_skip)


def test_bad_gamma():
    with pytest.raises(ValueError, match="gamma"):
        LazyActWrapper(CountingEnv(), gamma=1.5)


def test_unsupported_inner_action_space():
    inner = spaces.Tuple((spaces.Discrete(2), spaces.Discrete(3)))
    with pytest.raises(TypeError, match=r"Unsupported inner action space.*Discrete, MultiDiscrete, MultiBinary, Box"):
        LazyActWrapper(CountingEnv(action_space=inner))


@pytest.mark.parametrize("action", [(4, 0), (-1, 0), (1.5, 0), np.array([4, 0]), np.array([0, 2]), np.array([1])])
def test_bad_actions(action):
    env = LazyActWrapper(CountingEnv(), max_skip=3)
    env.reset()
    with pytest.raises(ValueError):
        env.step(action)


def test_monitor_inside_counts_primitive_steps_and_raw_rewards():
    vec_env = make_lazy_vec_env("CartPole-v1", n_envs=2, max_skip=4, gamma=0.9, seed=0)
    assert all(vec_env.env_is_wrapped(Monitor))
    vec_env.reset()
    steps = np.zeros(2, dtype=int)
    rewards = np.zeros(2)
    episodes = []
    for _ in range(200):
        actions = np.array([vec_env.action_space.sample() for _ in range(2)])
        _, _, dones, infos = vec_env.step(actions)
        for i, info in enumerate(infos):
            steps[i] += info["lazyact"]["steps"]
            rewards[i] += info["lazyact"]["undiscounted_reward"]
            if dones[i]:
                episodes.append((info["episode"]["l"], info["episode"]["r"], steps[i], rewards[i]))
                steps[i], rewards[i] = 0, 0.0
    assert episodes
    for monitor_length, monitor_reward, counted_steps, counted_reward in episodes:
        assert monitor_length == counted_steps
        assert monitor_reward == pytest.approx(counted_reward)


def test_frame_stack_inside_the_wrapper():
    env = make_lazy_env("CartPole-v1", max_skip=2, frame_stack=3)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (12,)
    obs, *_ = env.step((2, 0))  # three primitive steps: the stack holds the three newest frames
    assert obs.shape == (12,)
    assert not np.allclose(obs[:4], obs[8:])


def test_atari_preprocessing_and_frame_stack_run_per_primitive_step():
    ale_py = pytest.importorskip("ale_py")
    gym.register_envs(ale_py)
    from sb3_lazyact import make_lazy_atari_env

    env = make_lazy_atari_env("PongNoFrameskip-v4", n_envs=1, max_skip=3, seed=0)
    assert env.observation_space.shape == (84, 84, 4)
    assert env.action_space == spaces.MultiDiscrete([4, 6])
    env.reset()
    total_steps = 0
    for _ in range(15):
        obs, _, _, infos = env.step(np.array([[3, 2]]))
        total_steps += infos[0]["lazyact"]["steps"]
    assert total_steps == 60  # every decision ran 4 primitive (frame-skipped) steps
    # The 4 stacked frames are the 4 newest primitive observations, not 4 decisions apart: consecutive
    # frames of a moving paddle differ, and so do the first and last
    frames = obs[0].transpose(2, 0, 1).astype(int)
    assert all(np.abs(frames[i + 1] - frames[i]).sum() > 0 for i in range(3))
