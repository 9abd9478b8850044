"""The deterministic skip-length rules ("mode", "mean", "median", "sample") agree on every acting path."""

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.env_util import make_vec_env

from sb3_lazyact import LazyPPO, evaluate_lazy_policy, export_lazy_actor
from sb3_lazyact.common.distributions import deterministic_skip_length

from .test_deploy import run_exported, sample_obs


def test_rules_on_hand_computed_distributions():
    probs = th.tensor([[0.5, 0.0, 0.5], [0.6, 0.1, 0.3], [0.1, 0.8, 0.1], [0.9, 0.05, 0.05]])
    logits = th.log(probs + 1e-12)
    np.testing.assert_array_equal(deterministic_skip_length(logits, "mode"), [0, 0, 1, 0])
    # E[k] = 1.0, 0.7, 1.0, 0.15 -> rounded 1, 1, 1, 0
    np.testing.assert_array_equal(deterministic_skip_length(logits, "mean"), [1, 1, 1, 0])
    # cumulative P(K <= k): (0.5, 0.5, 1), (0.6, 0.7, 1), (0.1, 0.9, 1), (0.9, 0.95, 1)
    np.testing.assert_array_equal(deterministic_skip_length(logits, "median"), [0, 0, 1, 0])
    with pytest.raises(
        ValueError, match=r"deterministic_skip must be one of \('mode', 'mean', 'median', 'sample'\), got 'quantile'"
    ):
        deterministic_skip_length(logits, "quantile")


def test_median_follows_the_mass_where_mode_and_mean_do_not():
    # bimodal (act now or hold long): the mean falls on a length pi_k never takes, the median on the heavier mode;
    # spread (the single likeliest length is 0, most of the mass is on long ones): the mode skips nothing
    probs = th.tensor([[0.45, 0.0, 0.0, 0.0, 0.55], [0.3, 0.175, 0.175, 0.175, 0.175], [0.55, 0.0, 0.0, 0.0, 0.45]])
    logits = th.log(probs + 1e-12)
    np.testing.assert_array_equal(deterministic_skip_length(logits, "mean"), [2, 2, 2])
    np.testing.assert_array_equal(deterministic_skip_length(logits, "mode"), [4, 0, 0])
    np.testing.assert_array_equal(deterministic_skip_length(logits, "median"), [4, 2, 0])


def _spread_model() -> LazyPPO:
    model = LazyPPO(
        "MlpPolicy",
        "CartPole-v1",
        max_skip=4,
        n_steps=16,
        batch_size=16,
        seed=0,
        policy_kwargs=dict(deterministic_skip="mean"),
    )
    with th.no_grad():  # a skip head whose mode is k = 0 but whose mean varies with the state
        model.policy.skip_net.weight.normal_(0.0, 3.0)
        model.policy.skip_net.bias.copy_(th.tensor([1.0, 0.0, 0.0, 0.0, 0.8]))
        model.policy.action_net.weight.mul_(50.0)
    return model


@pytest.mark.parametrize("rule", ["mean", "median"])
def test_rule_in_predict_differs_from_the_mode_and_follows_pi_k(rule):
    model = _spread_model()
    model.policy.deterministic_skip = rule
    obs = sample_obs(model.observation_space, n=256)
    actions, _ = model.predict(obs, deterministic=True)
    with th.no_grad():
        logits = model.policy.get_distribution(model.policy.obs_to_tensor(obs)[0]).skip_distribution.distribution.logits
    np.testing.assert_array_equal(actions[:, 0], deterministic_skip_length(logits, rule).numpy())
    assert not np.array_equal(actions[:, 0], deterministic_skip_length(logits, "mode").numpy())


@pytest.mark.parametrize("rule", ["mean", "median"])
@pytest.mark.parametrize("fmt", ["onnx", "torchscript"])
def test_exported_actor_uses_the_policys_rule(fmt, rule, tmp_path):
    model = _spread_model()
    model.policy.deterministic_skip = rule
    obs = sample_obs(model.observation_space, n=256)
    expected, _ = model.predict(obs, deterministic=True)
    skips, actions = run_exported(export_lazy_actor(model, tmp_path / f"actor.{fmt}", format=fmt), fmt, obs)
    np.testing.assert_array_equal(skips, expected[:, 0])
    np.testing.assert_array_equal(actions, expected[:, 1])


def test_runner_paths_agree_and_the_rule_survives_save_and_load(tmp_path):
    model = _spread_model()
    results = [
        evaluate_lazy_policy(
            model, make_vec_env("CartPole-v1", n_envs=1, seed=3), n_eval_episodes=3, use_actor_module=use_module
        )
        for use_module in (True, False)
    ]
    assert results[0]["skip_ratio"] == results[1]["skip_ratio"] and results[0]["inferences"] == results[1]["inferences"]
    model.save(tmp_path / "mean")
    loaded = LazyPPO.load(tmp_path / "mean")
    assert loaded.policy.deterministic_skip == "mean"
    obs = sample_obs(model.observation_space)
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])


def test_an_unknown_rule_is_refused():
    with pytest.raises(
        ValueError, match=r"deterministic_skip must be one of \('mode', 'mean', 'median', 'sample'\), got 'quantile'"
    ):
        LazyPPO("MlpPolicy", "CartPole-v1", policy_kwargs=dict(deterministic_skip="quantile"))


def test_sample_rule_draws_from_pi_k_and_takes_the_actions_mode():
    probs = th.tensor([[0.2, 0.5, 0.3]]).repeat(20_000, 1)
    th.manual_seed(0)
    drawn = deterministic_skip_length(th.log(probs), "sample")
    frequencies = np.bincount(drawn.numpy(), minlength=3) / len(drawn)
    np.testing.assert_allclose(frequencies, [0.2, 0.5, 0.3], atol=0.015)
    model = _spread_model()
    model.policy.deterministic_skip = "sample"
    obs = sample_obs(model.observation_space, n=512)
    th.manual_seed(1)
    actions, _ = model.predict(obs, deterministic=True)
    obs_tensor = model.policy.obs_to_tensor(obs)[0]
    with th.no_grad():
        distribution = model.policy.get_distribution(obs_tensor)
        mode_given_skip = distribution.action_distribution(th.as_tensor(actions[:, 0])).mode()
    # the skip length is drawn (not the mode everywhere), the action is the mode at that skip length
    assert len(np.unique(actions[:, 0])) > 1
    np.testing.assert_array_equal(actions[:, 1], mode_given_skip.numpy())


@pytest.mark.parametrize("fmt", ["onnx", "torchscript"])
def test_exported_actor_samples_with_the_sample_rule(fmt, tmp_path):
    model = _spread_model()
    model.policy.deterministic_skip = "sample"
    obs = np.repeat(sample_obs(model.observation_space, n=1), 4000, axis=0)
    skips, _ = run_exported(export_lazy_actor(model, tmp_path / f"actor.{fmt}", format=fmt), fmt, obs)
    with th.no_grad():
        logits = model.policy.get_distribution(model.policy.obs_to_tensor(obs[:1])[0]).skip_distribution.distribution.logits
    expected = th.softmax(logits, dim=1)[0].numpy()
    frequencies = np.bincount(np.asarray(skips).astype(int), minlength=len(expected)) / len(skips)
    np.testing.assert_allclose(frequencies, expected, atol=0.03)
