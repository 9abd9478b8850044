"""The shared lazy core: decision cost, truncation bootstrap, parameter groups, settings and the evaluation hook."""

import numpy as np
import pytest
import torch as th
from torch import nn

from sb3_lazyact import evaluate_lazy_policy
from sb3_lazyact.common.semi_mdp import (
    bootstrap_truncation,
    converted_rollout,
    decision_cost,
    decisions_at_target,
    decisions_per_rollout,
    epochs_at_target,
    rollout_batch_size,
)
from sb3_lazyact.common.training import (
    LAZY_PPO_SETTINGS,
    ON_POLICY_ARGUMENTS,
    lazy_parameter_groups,
    on_policy_arguments,
    set_learning_rate,
    trainable_parameters,
)
from sb3_lazyact.common.validation import check_lazy_settings


def test_ratio_cost_by_hand():
    # 1 - (1 - 0.6) * 3 = -0.2
    assert decision_cost(1.0, 3, "ratio", 0.6) == pytest.approx(-0.2)
    costs = decision_cost(np.ones(2, dtype=np.float32), np.array([1.0, 4.0], dtype=np.float32), "ratio", 0.75)
    np.testing.assert_allclose(costs, [0.75, 0.0])
    assert costs.dtype == np.float32


def test_ratio_cost_is_zero_on_average_at_the_target():
    # n = 1 and 3: skip ratio (0 + 2) / 4 = 0.5, costs 0.5 and -0.5
    costs = decision_cost(np.ones(2), np.array([1.0, 3.0]), "ratio", 0.5)
    np.testing.assert_allclose(costs, [0.5, -0.5])
    assert costs.sum() == 0.0


def test_constant_cost_is_the_inference_cost():
    assert decision_cost(1.0, 7, "constant", 0.8) == 1.0


@pytest.mark.parametrize("cost_horizon, expected_cost", [("discounted", 0.5 + 0.81 * 2.0), ("myopic", 0.5)])
def test_bootstrap_truncation_by_hand(cost_horizon, expected_cost):
    # gamma = 0.9, n = 2: R + 0.81 V, and c + 0.81 C only for the discounted cost critic
    reward, cost = bootstrap_truncation(1.0, 0.5, 0.9**2, 10.0, 2.0, cost_horizon)
    assert reward == pytest.approx(1.0 + 8.1)
    assert cost == pytest.approx(expected_cost)


def test_bootstrap_truncation_keeps_float32_entries():
    rewards, costs = np.ones(2, dtype=np.float32), np.zeros(2, dtype=np.float32)
    rewards[0], costs[0] = bootstrap_truncation(rewards[0], costs[0], np.float32(0.5), 2.0, 4.0, "discounted")
    np.testing.assert_allclose(rewards, [2.0, 1.0])
    np.testing.assert_allclose(costs, [2.0, 0.0])


class TinyLazyPolicy(nn.Module):
    def __init__(self, continuous: bool = False) -> None:
        super().__init__()
        self.body = nn.Linear(3, 4)
        self.skip_net = nn.Linear(4, 2)
        self.action_net = nn.Linear(6, 2)
        self.value_net = nn.Linear(4, 1)
        self.cost_value_net = nn.Linear(4, 1)
        self.log_std = nn.Parameter(th.zeros(2)) if continuous else None


def test_epochs_at_target_by_hand():
    assert epochs_at_target(5, 0.0) == 5
    assert epochs_at_target(5, 0.4) == 8  # round(8.33): 2 mini-batches of 800 of 8 x 60 x 3 decisions, 16 steps
    assert epochs_at_target(5, 0.2) == 6 and epochs_at_target(10, 0.5) == 20
    assert epochs_at_target(1, 0.1) == 1  # at least one epoch


def test_decisions_per_rollout_by_hand():
    assert decisions_per_rollout(100, 0.0) == 100
    assert decisions_per_rollout(100, 0.4) == 60 and decisions_per_rollout(128, 0.4) == 77  # round(76.8)
    assert decisions_per_rollout(1, 0.8) == 1  # at least one decision


def test_decisions_at_target_by_hand():
    assert decisions_at_target(2048, 64, 0.0) == (2048, 64)
    assert decisions_at_target(128, 256, 0.4) == (77, 154)  # round(76.8), round(153.6)
    assert decisions_at_target(256, 32, 0.8) == (51, 6)
    assert decisions_at_target(3, 2, 0.6) == (1, 2)  # at least one decision and a mini-batch of two


def test_rollout_batch_size_caps_at_the_rollout():
    assert rollout_batch_size(51, 6, 8) == 48  # CartPole's 256 of 8 x 32 at eps 0.8
    assert rollout_batch_size(40, 6, 8) == 40
    assert rollout_batch_size(51, 1, 1) == 2


def test_converted_rollout_keeps_given_settings_and_caps_the_converted_batch():
    # CartPole's rl-zoo PPO (32 steps, 256 per mini-batch) on 8 envs at eps 0.8: 6 decisions, 51 capped at 48
    assert converted_rollout(32, 256, 0.8, 8, {}) == (6, 48)
    # a given n_steps is taken as it is (decisions), and the converted mini-batch is capped at its rollout
    assert converted_rollout(32, 256, 0.8, 8, {"n_steps": 4}) == (4, 32)
    # a given mini-batch is never capped or converted
    assert converted_rollout(32, 256, 0.8, 8, {"n_steps": 64, "batch_size": 1000}) == (64, 1000)
    assert converted_rollout(2048, 64, 0.0, 1, {"learning_rate": 1e-3}) == (2048, 64)


def test_heads_freeze_the_body_and_the_skip_head_gets_its_own_group():
    policy = TinyLazyPolicy(continuous=True)
    groups = lazy_parameter_groups(policy, "heads", skip_lr_scale=5.0)
    assert not any(p.requires_grad for p in policy.body.parameters())
    assert all(p.requires_grad for name in ("skip_net", "action_net", "value_net") for p in getattr(policy, name).parameters())
    assert groups[1]["params"] == list(policy.skip_net.parameters()) and groups[1]["lr_scale"] == 5.0
    assert groups[0]["lr_scale"] == 1.0
    assert {id(p) for p in groups[0]["params"]} == {
        id(p) for p in trainable_parameters(policy, "heads") if all(p is not q for q in policy.skip_net.parameters())
    }
    assert any(p is policy.log_std for p in groups[0]["params"])
    optimizer = th.optim.Adam(groups, lr=1.0)
    set_learning_rate(optimizer, 2e-3)
    assert [group["lr"] for group in optimizer.param_groups] == [2e-3, pytest.approx(1e-2)]


def test_all_trains_every_parameter():
    policy = TinyLazyPolicy()
    lazy_parameter_groups(policy, "heads", 1.0)
    groups = lazy_parameter_groups(policy, "all", 1.0)
    assert all(p.requires_grad for p in policy.parameters())
    assert sum(len(group["params"]) for group in groups) == len(list(policy.parameters()))


def test_check_lazy_settings():
    assert check_lazy_settings("ratio", "myopic", "heads", 2) == ("ratio", "myopic", "heads", 2.0)
    with pytest.raises(ValueError, match="trainable"):
        check_lazy_settings("ratio", "myopic", "body", 1.0)
    with pytest.raises(ValueError, match="skip_lr_scale"):
        check_lazy_settings("ratio", "myopic", "all", 0.0)
    with pytest.raises(ValueError, match="cost_horizon='discounted'"):
        check_lazy_settings("constant", "myopic", "all", 1.0)


def test_evaluate_lazy_policy_hands_a_model_with_evaluate_lazy_to_it():
    class SelfEvaluating:
        def evaluate_lazy(self, env, n_eval_episodes, deterministic, count_flops):
            return {"mean_reward": 1.0, "episode_rewards": [1.0], "episode_lengths": [3], "env": env}

    result = evaluate_lazy_policy(SelfEvaluating(), "an env", n_eval_episodes=1)
    assert result == {"mean_reward": 1.0, "env": "an env"}
    with pytest.raises(ValueError, match="not supported for SelfEvaluating models"):
        evaluate_lazy_policy(SelfEvaluating(), "an env", quantize=True)


def test_constructor_arguments_reach_sb3_and_the_model_by_name():
    arguments = {name: f"value of {name}" for name in (*ON_POLICY_ARGUMENTS, *LAZY_PPO_SETTINGS)}
    kwargs = on_policy_arguments({**arguments, "self": None, "max_skip": 2})
    assert kwargs == {
        **{name: f"value of {name}" for name in ON_POLICY_ARGUMENTS},
        "use_sde": False,
        "sde_sample_freq": -1,
        "_init_setup_model": False,
    }
    with pytest.raises(KeyError, match=r"lack \['seed', 'device'\]"):
        on_policy_arguments({name: 0 for name in ON_POLICY_ARGUMENTS if name not in ("seed", "device")})
    # both algorithms keep the settings SB3 does not store, and start their counters at 0
    from sb3_lazyact import LazyMAPPO, LazyPPO
    from tests.test_mappo import TargetMatchEnv

    settings = dict(batch_size=6, n_epochs=3, clip_range=0.15, normalize_advantage=False, skip_ent_coef=0.02, cost_vf_coef=0.3)
    ppo = LazyPPO("MlpPolicy", "CartPole-v1", n_steps=8, max_grad_norm=0.7, verbose=0, seed=3, device="cpu", **settings)
    mappo = LazyMAPPO("MlpPolicy", TargetMatchEnv, n_envs=1, n_steps=4, max_grad_norm=0.7, seed=3, **settings)
    for model in (ppo, mappo):
        kept = {name: getattr(model, name) for name in settings}
        if callable(kept["clip_range"]):  # LazyPPO's _setup_model makes it a schedule, as SB3's PPO does
            kept["clip_range"] = kept["clip_range"](1.0)
        assert kept == settings
        assert (model.max_grad_norm, model.seed, model.use_sde, model.sde_sample_freq) == (0.7, 3, False, -1)
        assert model.num_decisions == 0 and model._n_gradient_steps == 0
    assert ppo.n_steps == 8 and mappo.n_steps == 4
