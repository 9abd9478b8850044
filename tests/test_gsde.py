"""gSDE (generalised state-dependent exploration) in the lazy policy and LazyPPO, and from a gSDE PPO."""

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.distributions import StateDependentNoiseDistribution
from stable_baselines3.common.utils import ConstantSchedule

from sb3_lazyact import LazyPPO, evaluate_lazy_policy
from sb3_lazyact.common.deploy import build_lazy_actor
from sb3_lazyact.common.policies import LazyActorCriticPolicy
from sb3_lazyact.common.wrappers import composite_action_space

OBS_SPACE = spaces.Box(-1, 1, shape=(3,), dtype=np.float32)


def gsde_policy(**kwargs) -> LazyActorCriticPolicy:
    return LazyActorCriticPolicy(
        OBS_SPACE,
        composite_action_space(spaces.Box(-2, 2, shape=(2,)), 4),
        ConstantSchedule(1e-3),
        use_sde=True,
        net_arch=[8],
        **kwargs,
    )


@pytest.fixture(scope="module")
def gsde_ppo() -> PPO:
    ppo = PPO(
        "MlpPolicy",
        "Pendulum-v1",
        n_steps=64,
        batch_size=64,
        use_sde=True,
        sde_sample_freq=4,
        seed=0,
        policy_kwargs=dict(net_arch=[16], log_std_init=-1.0),
    )
    return ppo.learn(256)


def test_gsde_noise_is_held_between_draws_and_drawn_per_env():
    th.manual_seed(0)
    policy = gsde_policy()
    assert isinstance(policy.action_dist, StateDependentNoiseDistribution)
    latent_dim = policy.mlp_extractor.latent_dim_pi
    # the std's parameter is SB3's gSDE shape: one row per latent feature
    assert policy.log_std is not None and tuple(policy.log_std.shape) == (latent_dim, 2)
    obs = th.rand(4, 3) * 2 - 1
    same_obs = obs[:1].repeat(4, 1)
    with th.no_grad():
        policy.reset_noise(4)
        first = policy.get_distribution(obs).action_distribution(th.zeros(4, dtype=th.long))
        noise = first.sample() - first.mode()
        again = policy.get_distribution(obs).action_distribution(th.zeros(4, dtype=th.long))
        th.testing.assert_close(again.sample() - again.mode(), noise)  # held until the next draw
        per_env = policy.get_distribution(same_obs).action_distribution(th.zeros(4, dtype=th.long))
        per_env_noise = per_env.sample() - per_env.mode()
        assert not th.allclose(per_env_noise[0], per_env_noise[1])  # one exploration matrix per env
        policy.reset_noise(4)
        redrawn = policy.get_distribution(obs).action_distribution(th.zeros(4, dtype=th.long))
        assert not th.allclose(redrawn.sample() - redrawn.mode(), noise)
        # the noise is latent_pi @ W, the same at every k; the mean depends on k
        latent = policy.mlp_extractor.forward_actor(policy.extract_features(obs))
        at_k3 = policy.get_distribution(obs).action_distribution(th.full((4,), 3))
        th.testing.assert_close(
            at_k3.sample() - at_k3.mode(), th.bmm(latent.unsqueeze(1), policy.action_dist.exploration_matrices).squeeze(1)
        )
        # the deterministic action does not depend on the noise
        deterministic = policy._predict(obs, deterministic=True)
        policy.reset_noise(4)
        th.testing.assert_close(policy._predict(obs, deterministic=True), deterministic)


def test_gsde_joint_log_prob_and_entropy():
    th.manual_seed(1)
    policy = gsde_policy()
    obs = th.rand(16, 3) * 2 - 1
    with th.no_grad():
        actions, _, _, skip_log_prob, action_log_prob = policy(obs)
        _, _, skip_lp, action_lp, skip_entropy, action_entropy = policy.evaluate_actions(obs, actions)
    th.testing.assert_close(skip_lp, skip_log_prob)
    th.testing.assert_close(action_lp, action_log_prob)
    # SB3's gSDE Gaussian: std^2 = latent^2 @ exp(log_std)^2, per action dimension
    latent = policy.mlp_extractor.forward_actor(policy.extract_features(obs)).detach()
    skips = actions[:, 0].long()
    means = policy.action_net(th.cat([latent, th.nn.functional.one_hot(skips, 5).float()], dim=1)).detach()
    std = th.sqrt(latent**2 @ th.exp(policy.log_std.detach()) ** 2 + policy.action_dist.epsilon)
    expected = th.distributions.Normal(means, std)
    th.testing.assert_close(action_lp, expected.log_prob(actions[:, 1:]).sum(dim=1))
    th.testing.assert_close(action_entropy, expected.entropy().sum(dim=1))
    assert th.isfinite(skip_entropy).all()


def test_gsde_needs_a_continuous_action():
    with pytest.raises(ValueError, match=r"use_sde=True .*Box"):
        LazyActorCriticPolicy(OBS_SPACE, composite_action_space(spaces.Discrete(3), 4), ConstantSchedule(1e-3), use_sde=True)
    with pytest.raises(ValueError, match=r"use_sde=True \(gSDE\) needs a continuous \(Box\) action.*MultiDiscrete"):
        LazyPPO("MlpPolicy", "CartPole-v1", use_sde=True)
    with pytest.raises(TypeError, match="sde_sample_freq"):
        LazyPPO("MlpPolicy", "Pendulum-v1", use_sde=True, sde_sample_freq=2.5)
    # SB3 reads any sde_sample_freq <= 0 as "once per rollout"; a PPO converted with one keeps it
    assert LazyPPO("MlpPolicy", "Pendulum-v1", use_sde=True, sde_sample_freq=0).sde_sample_freq == 0
    with pytest.raises(TypeError, match="use_sde"):
        LazyPPO("MlpPolicy", "Pendulum-v1", use_sde="yes")
    with pytest.raises(ValueError, match="squash_output"):
        gsde_policy(squash_output=True)


def test_gsde_trains_from_scratch():
    model = LazyPPO("MlpPolicy", "Pendulum-v1", target_skip_ratio=0.5, use_sde=True, n_steps=16, batch_size=16, seed=0)
    assert isinstance(model.policy.action_dist, StateDependentNoiseDistribution)
    log_std = model.policy.log_std.detach().clone()
    model.learn(64)
    assert model.num_timesteps >= 64 and not th.allclose(model.policy.log_std, log_std)


def test_from_a_gsde_ppo_acts_and_explores_as_the_ppo(gsde_ppo):
    model = LazyPPO.from_ppo(gsde_ppo, "Pendulum-v1", max_skip=4, target_skip_ratio=0.5, seed=0)
    assert model.use_sde and model.sde_sample_freq == 4 and model.policy.use_sde
    th.testing.assert_close(model.policy.log_std, gsde_ppo.policy.log_std)
    rng = np.random.default_rng(0)
    obs = rng.uniform(-1, 1, size=(32, 3)).astype(np.float32)
    ppo_actions, _ = gsde_ppo.predict(obs, deterministic=True)
    lazy_actions, _ = model.predict(obs, deterministic=True)
    np.testing.assert_allclose(lazy_actions[:, 1:], ppo_actions, atol=1e-5)
    # with the PPO's exploration matrix, the lazy policy samples the PPO's action at every k (before clipping)
    obs_tensor = th.as_tensor(obs)
    with th.no_grad():
        gsde_ppo.policy.reset_noise(1)
        model.policy.action_dist.exploration_mat = gsde_ppo.policy.action_dist.exploration_mat.clone()
        model.policy.action_dist.exploration_matrices = gsde_ppo.policy.action_dist.exploration_matrices.clone()
        ppo_sampled = gsde_ppo.policy.get_distribution(obs_tensor).sample()
        distribution = model.policy.get_distribution(obs_tensor)
        for skip in range(5):
            lazy_sampled = distribution.action_distribution(th.full((32,), skip)).sample()
            th.testing.assert_close(lazy_sampled, ppo_sampled, atol=1e-5, rtol=1e-5)
    # converting a gSDE PPO without gSDE cannot keep its std: a clear error
    with pytest.raises(ValueError, match=r"log_std.*use_sde"):
        LazyPPO.from_ppo(gsde_ppo, "Pendulum-v1", max_skip=4, target_skip_ratio=0.5, use_sde=False)


def test_gsde_rollouts_draw_the_noise_every_sde_sample_freq_decisions(gsde_ppo, monkeypatch):
    model = LazyPPO.from_ppo(
        gsde_ppo, "Pendulum-v1", max_skip=4, target_skip_ratio=0.5, n_steps=8, batch_size=8, n_epochs=1, seed=0
    )
    draws: list[int] = []
    reset_noise = model.policy.reset_noise

    def counting_reset_noise(n_envs: int = 1) -> None:
        draws.append(n_envs)
        reset_noise(n_envs)

    monkeypatch.setattr(model.policy, "reset_noise", counting_reset_noise)
    model.learn(8 * 5)  # one rollout of 8 decisions spans more than 8 primitive steps
    n_rollouts = model._n_updates
    assert n_rollouts >= 1
    # per rollout: one draw at its start, one at decisions 0 and 4 (sde_sample_freq=4), one per mini-batch of train()
    assert draws.count(model.n_envs) == 3 * n_rollouts
    assert draws.count(model.batch_size) == n_rollouts


def test_gsde_model_saves_loads_and_resumes(gsde_ppo, tmp_path):
    model = LazyPPO.from_ppo(
        gsde_ppo, "Pendulum-v1", max_skip=4, target_skip_ratio=0.5, n_steps=16, batch_size=16, n_epochs=2, seed=0
    )
    model.learn(64)
    model.save(tmp_path / "lazy.zip")
    loaded = LazyPPO.load(tmp_path / "lazy.zip", env=model.get_env())
    assert loaded.use_sde and loaded.sde_sample_freq == model.sde_sample_freq
    assert isinstance(loaded.policy.action_dist, StateDependentNoiseDistribution)
    th.testing.assert_close(loaded.policy.log_std, model.policy.log_std)
    obs = np.random.default_rng(1).uniform(-1, 1, size=(8, 3)).astype(np.float32)
    np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    steps = loaded.num_timesteps
    loaded.learn(32, reset_num_timesteps=False)
    assert loaded.num_timesteps > steps


def test_gsde_model_deploys_and_exports(gsde_ppo):
    model = LazyPPO.from_ppo(gsde_ppo, "Pendulum-v1", max_skip=4, target_skip_ratio=0.5, seed=0)
    obs = np.random.default_rng(2).uniform(-1, 1, size=(16, 3)).astype(np.float32)
    skips, actions = build_lazy_actor(model)(th.as_tensor(obs))
    expected, _ = model.predict(obs, deterministic=True)
    np.testing.assert_array_equal(skips.numpy(), expected[:, 0])
    np.testing.assert_allclose(actions.numpy(), expected[:, 1:], atol=1e-5)
    result = evaluate_lazy_policy(model, "Pendulum-v1", n_eval_episodes=1, count_flops=False)
    assert result["inferences"] < result["steps"]


def test_lazy_impala_refuses_a_gsde_ppo(gsde_ppo):
    pytest.importorskip("ray")
    from sb3_lazyact.impala import LazyIMPALA

    with pytest.raises(ValueError, match="gSDE"):
        LazyIMPALA.from_ppo(gsde_ppo, "Pendulum-v1", max_skip=4, target_skip_ratio=0.5)
