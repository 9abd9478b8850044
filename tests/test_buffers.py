import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from sb3_lazyact.common.buffers import LazyRolloutBuffer, semi_mdp_gae


def test_semi_mdp_gae_against_a_hand_worked_reference():
    # One env, three decisions of 1, 3 and 2 primitive steps; gamma = 0.5, lambda = 0.5
    gamma, lam = 0.5, 0.5
    rewards = np.array([[1.0], [2.0], [3.0]], dtype=np.float32)
    values = np.array([[0.5], [1.0], [2.0]], dtype=np.float32)
    discounts = np.array([[gamma**1], [gamma**3], [gamma**2]], dtype=np.float32)
    starts = np.zeros((3, 1), dtype=np.float32)
    last_values = np.array([4.0], dtype=np.float32)
    advantages, returns = semi_mdp_gae(rewards, values, starts, discounts, last_values, np.array([False]), lam)
    # delta_2 = 3 + 0.25 * 4 - 2 = 2;        A_2 = 2
    # delta_1 = 2 + 0.125 * 2 - 1 = 1.25;    A_1 = 1.25 + 0.125 * 0.5 * 2 = 1.375
    # delta_0 = 1 + 0.5 * 1 - 0.5 = 1;       A_0 = 1 + 0.5 * 0.5 * 1.375 = 1.34375
    np.testing.assert_allclose(advantages[:, 0], [1.34375, 1.375, 2.0])
    np.testing.assert_allclose(returns[:, 0], [1.84375, 2.375, 4.0])


def test_semi_mdp_gae_stops_at_episode_boundaries():
    rewards = np.array([[1.0], [1.0]], dtype=np.float32)
    values = np.array([[10.0], [10.0]], dtype=np.float32)
    discounts = np.full((2, 1), 0.9, dtype=np.float32)
    starts = np.array([[0.0], [1.0]], dtype=np.float32)  # decision 1 starts a new episode
    advantages, _ = semi_mdp_gae(rewards, values, starts, discounts, np.array([10.0]), np.array([True]), 1.0)
    # both decisions end their episode: A = r - V
    np.testing.assert_allclose(advantages[:, 0], [-9.0, -9.0])


def test_rollout_buffer_computes_both_critics_with_the_per_decision_discount():
    obs_space = spaces.Box(-1, 1, shape=(1,))
    action_space = spaces.MultiDiscrete([3, 2])
    buffer = LazyRolloutBuffer(2, obs_space, action_space, gamma=0.5, gae_lambda=1.0, n_envs=1)
    for reward, cost, n in [(1.0, 0.5, 1), (2.0, -0.5, 2)]:
        buffer.add(
            np.zeros((1, 1), dtype=np.float32),
            np.array([[n - 1, 0]]),
            np.array([reward]),
            np.array([0.0]),
            th.zeros(1, 1),
            th.zeros(1),
            cost=np.array([cost]),
            cost_value=th.zeros(1, 1),
            discount=np.array([0.5**n]),
            primitive_steps=np.array([n]),
        )
    buffer.compute_returns_and_advantage(th.tensor([[8.0]]), np.array([False]), last_cost_values=th.tensor([[4.0]]))
    # reward: R_1 = 2 + 0.25 * 8 = 4; R_0 = 1 + 0.5 * 4 = 3
    np.testing.assert_allclose(buffer.returns[:, 0], [3.0, 4.0])
    # cost: C_1 = -0.5 + 0.25 * 4 = 0.5; C_0 = 0.5 + 0.5 * 0.5 = 0.75
    np.testing.assert_allclose(buffer.cost_returns[:, 0], [0.75, 0.5])
    buffer.compute_returns_and_advantage(
        th.tensor([[8.0]]), np.array([False]), last_cost_values=th.tensor([[4.0]]), myopic_cost=True
    )
    np.testing.assert_allclose(buffer.cost_returns[:, 0], [0.5, -0.5])
    np.testing.assert_array_equal(buffer.primitive_steps[:, 0], [1, 2])
    samples = next(buffer.get(batch_size=2))
    assert sorted(samples.cost_returns.tolist()) == pytest.approx([-0.5, 0.5])
    assert samples.old_cost_values.shape == (2,)
