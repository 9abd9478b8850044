import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.utils import ConstantSchedule

from sb3_lazyact import LazyActWrapper, LazyPPO, skip_ratio
from sb3_lazyact.common.policies import LazyActorCriticCnnPolicy, LazyActorCriticPolicy, no_skip_bias
from sb3_lazyact.common.wrappers import composite_action_space

OBS_SPACE = spaces.Box(-1, 1, shape=(3,), dtype=np.float32)


def make_policy(inner: spaces.Space, max_skip: int = 4, **kwargs) -> LazyActorCriticPolicy:
    return LazyActorCriticPolicy(OBS_SPACE, composite_action_space(inner, max_skip), ConstantSchedule(1e-3), **kwargs)


@pytest.mark.parametrize(
    "inner", [spaces.Discrete(3), spaces.MultiDiscrete([2, 3]), spaces.MultiBinary(2), spaces.Box(-1, 1, shape=(2,))]
)
def test_joint_log_prob_is_the_sum_of_the_factors(inner):
    th.manual_seed(0)
    policy = make_policy(inner)
    obs = th.rand(16, 3) * 2 - 1
    actions, values, cost_values, skip_log_prob, action_log_prob = policy(obs)
    assert actions.shape == (16, 1 + (inner.shape[0] if inner.shape else 1))
    assert values.shape == cost_values.shape == (16, 1)
    distribution = policy.get_distribution(obs)
    skips, inner_actions = distribution.split(actions)
    manual_skip = th.log_softmax(policy.skip_net(policy.mlp_extractor.forward_actor(obs)), dim=1)[th.arange(16), skips]
    th.testing.assert_close(skip_log_prob, manual_skip)
    th.testing.assert_close(distribution.log_prob(actions), skip_log_prob + action_log_prob)
    th.testing.assert_close(
        action_log_prob, distribution.action_distribution(skips).log_prob(inner_actions), rtol=1e-5, atol=1e-5
    )
    _values2, _cost_values2, skip_lp2, action_lp2, skip_entropy, action_entropy = policy.evaluate_actions(obs, actions)
    th.testing.assert_close(skip_lp2 + action_lp2, skip_log_prob + action_log_prob)
    assert skip_entropy.shape == action_entropy.shape == (16,)
    # exact joint entropy = H(k) + E_k H(a | k) >= H(k)
    assert th.all(distribution.entropy() >= skip_entropy - 1e-6)


def test_action_depends_on_the_skip_when_conditioned():
    th.manual_seed(0)
    policy = make_policy(spaces.Discrete(3), condition_action_on_skip=True)
    with th.no_grad():
        policy.action_net.weight[:, -5:] = th.randn(3, 5) * 5
    distribution = policy.get_distribution(th.zeros(1, 3))
    logits = [distribution.action_distribution(th.tensor([k])).distribution.logits for k in range(5)]
    assert not th.allclose(logits[0], logits[4])
    unconditioned = make_policy(spaces.Discrete(3), condition_action_on_skip=False)
    assert unconditioned.action_net.in_features == unconditioned.mlp_extractor.latent_dim_pi


def test_deterministic_mode_takes_the_most_likely_skip():
    policy = make_policy(spaces.Discrete(2), max_skip=3)
    with th.no_grad():
        policy.skip_net.weight.zero_()
        policy.skip_net.bias.copy_(th.tensor([0.0, 0.0, 5.0, 0.0]))
    actions, _ = policy.predict(np.zeros((4, 3), dtype=np.float32), deterministic=True)
    np.testing.assert_array_equal(actions[:, 0], [2, 2, 2, 2])


def test_no_skip_bias():
    bias = no_skip_bias(9, 0.98)
    probs = th.softmax(bias, dim=0)
    assert probs[0].item() == pytest.approx(0.98)
    np.testing.assert_allclose(probs[1:].numpy(), 0.02 / 9, rtol=1e-5)
    with pytest.raises(ValueError, match="initial_no_skip_prob"):
        no_skip_bias(9, 1.0)


def test_skip_features_are_detached_by_default():
    policy = make_policy(spaces.Discrete(2))
    obs = th.rand(8, 3)
    policy.get_distribution(obs).skip_distribution.distribution.logits.sum().backward()
    assert all(p.grad is None or th.all(p.grad == 0) for p in policy.mlp_extractor.parameters())
    attached = make_policy(spaces.Discrete(2), detach_skip_features=False)
    attached.get_distribution(obs).skip_distribution.distribution.logits.sum().backward()
    assert any(p.grad is not None and th.any(p.grad != 0) for p in attached.mlp_extractor.parameters())


def test_cnn_policy_builds_on_images():
    image_space = spaces.Box(0, 255, shape=(3, 36, 36), dtype=np.uint8)
    policy = LazyActorCriticCnnPolicy(image_space, composite_action_space(spaces.Discrete(4), 9), ConstantSchedule(1e-3))
    actions, *_ = policy(th.randint(0, 255, (2, 3, 36, 36)).float())
    assert actions.shape == (2, 2)
    assert policy.skip_net.in_features == 512


def test_sde_needs_a_continuous_action():
    with pytest.raises(ValueError, match="use_sde"):
        make_policy(spaces.Discrete(3), use_sde=True)
    assert make_policy(spaces.Box(-1, 1, shape=(1,)), use_sde=True).use_sde


@pytest.fixture(scope="module")
def small_ppo():
    return PPO("MlpPolicy", "CartPole-v1", n_steps=64, batch_size=64, seed=0).learn(512)


@pytest.mark.parametrize("trainable", ["heads", "all"])
def test_from_ppo_acts_like_the_ppo_and_starts_at_the_target(small_ppo, trainable):
    model = LazyPPO.from_ppo(small_ppo, env="CartPole-v1", max_skip=9, target_skip_ratio=0.5, trainable=trainable, seed=0)
    rng = np.random.default_rng(0)
    obs = rng.uniform(-0.5, 0.5, size=(256, 4)).astype(np.float32)
    ppo_actions, _ = small_ppo.predict(obs, deterministic=True)
    lazy_actions, _ = model.predict(obs, deterministic=True)
    np.testing.assert_array_equal(lazy_actions[:, 1], ppo_actions)
    # the skip head starts state-independent, at the target: the sampled skip ratio is 0.5
    stochastic, _ = model.predict(np.repeat(obs, 8, axis=0), deterministic=False)
    assert abs(skip_ratio(stochastic[:, 0] + 1) - 0.5) < 0.05
    # whatever k is drawn, the deterministic action is the PPO's (zero weights on onehot(k))
    with th.no_grad():
        distribution = model.policy.get_distribution(th.as_tensor(obs))
        for skip in range(10):
            modes = distribution.action_distribution(th.full((256,), skip)).mode()
            np.testing.assert_array_equal(modes.numpy(), ppo_actions)
    th.testing.assert_close(model.policy.predict_values(th.as_tensor(obs)), small_ppo.policy.predict_values(th.as_tensor(obs)))
    trainable_names = {name for name, p in model.policy.named_parameters() if p.requires_grad}
    if trainable == "heads":
        assert trainable_names == {
            "skip_net.weight", "skip_net.bias", "action_net.weight", "action_net.bias",
            "value_net.weight", "value_net.bias", "cost_value_net.weight", "cost_value_net.bias",
        }  # fmt: skip
        optimised = {id(p) for group in model.policy.optimizer.param_groups for p in group["params"]}
        assert optimised == {id(p) for p in model.policy.parameters() if p.requires_grad}
        frozen = {name: p.clone() for name, p in model.policy.named_parameters() if not p.requires_grad}
        model.learn(256)
        for name, p in model.policy.named_parameters():
            if name in frozen:
                th.testing.assert_close(p, frozen[name])
    else:
        assert trainable_names == {name for name, _ in model.policy.named_parameters()}


def test_from_ppo_path_and_bad_inputs(small_ppo, tmp_path):
    small_ppo.save(tmp_path / "ppo.zip")
    model = LazyPPO.from_ppo(str(tmp_path / "ppo.zip"), env=gym.make("CartPole-v1"), max_skip=3)
    assert model.max_skip == 3 and model.gamma == small_ppo.gamma
    with pytest.raises(ValueError, match="observation_space mismatch"):
        LazyPPO.from_ppo(small_ppo, env="MountainCar-v0")
    with pytest.raises(ValueError, match="trainable"):
        LazyPPO.from_ppo(small_ppo, env="CartPole-v1", trainable="last")
    with pytest.raises(TypeError, match="ppo_model"):
        LazyPPO.from_ppo(object(), env="CartPole-v1")


def test_from_ppo_needs_an_env_it_can_wrap(small_ppo):
    with pytest.raises(ValueError, match="cannot be re-wrapped"):
        LazyPPO.from_ppo(small_ppo)
    lazy_env = LazyActWrapper(gym.make("CartPole-v1"), max_skip=9, gamma=small_ppo.gamma)
    assert LazyPPO.from_ppo(small_ppo, env=lazy_env).max_skip == 9
