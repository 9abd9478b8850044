"""LazyIMPALA: V-trace over semi-MDP decisions, the actors, the learner step, Ray actors, faults, save/load."""

import subprocess
import sys

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.utils import LinearSchedule

from sb3_lazyact import evaluate_lazy_policy
from sb3_lazyact.common.buffers import semi_mdp_gae, semi_mdp_vtrace
from sb3_lazyact.impala import LazyIMPALA
from tests.envs import ImageEnv, TargetEnv

ray = pytest.importorskip("ray")


# ---------------------------------------------------------------------------------------------------- V-trace
def test_vtrace_hand_computed_mixed_n_termination_and_truncation():
    # One env, gamma 0.9, four decisions:
    # 0: n=2 (R = 1 + 0.9), 1: n=3 and the episode terminates (R = 1 + 0.9 + 0.81), 2: n=1 in the next episode,
    # 3: k=2 asked but truncated after n=1 step, bootstrapped with V(s_T) = 3: R = 1 + 0.9 * 3, done.
    gamma = 0.9
    rewards = np.array([[1.9], [2.71], [1.0], [1.0 + 0.9 * 3.0]], dtype=np.float32)
    discounts = np.array([[gamma**2], [gamma**3], [gamma], [gamma]], dtype=np.float32)
    episode_starts = np.array([[1.0], [0.0], [1.0], [0.0]], dtype=np.float32)
    values = np.array([[1.0], [2.0], [0.5], [1.5]], dtype=np.float32)
    weights = np.array([[0.5], [2.0], [1.0], [0.8]])
    vs, advantages = semi_mdp_vtrace(
        rewards,
        values,
        episode_starts,
        discounts,
        last_values=np.array([100.0], dtype=np.float32),  # ignored: the last decision ended its episode
        dones=np.array([True]),
        log_rhos=np.log(weights),
        rho_bar=1.5,
        c_bar=1.0,
    )
    # rho = min(1.5, w) = [0.5, 1.5, 1, 0.8], c = min(1, w) = [0.5, 1, 1, 0.8]
    vs3 = 1.5 + 0.8 * (3.7 - 1.5)  # 3.26
    vs2 = 0.5 + 1.0 * (1.0 + 0.9 * 1.5 - 0.5) + 0.9 * 1.0 * (vs3 - 1.5)  # 3.934
    vs1 = 2.0 + 1.5 * (2.71 - 2.0)  # terminated: no bootstrap, 3.065
    vs0 = 1.0 + 0.5 * (1.9 + 0.81 * 2.0 - 1.0) + 0.81 * 0.5 * (vs1 - 2.0)  # 2.691325
    np.testing.assert_allclose(vs.ravel(), [vs0, vs1, vs2, vs3], rtol=1e-5)
    np.testing.assert_allclose(vs.ravel(), [2.691325, 3.065, 3.934, 3.26], rtol=1e-5)
    expected_advantages = [
        0.5 * (1.9 + 0.81 * vs1 - 1.0),
        1.5 * (2.71 - 2.0),
        1.0 * (1.0 + 0.9 * vs3 - 0.5),
        0.8 * (3.7 - 1.5),
    ]
    np.testing.assert_allclose(advantages.ravel(), expected_advantages, rtol=1e-5)


def test_vtrace_on_policy_equals_gae_lambda_one():
    rng = np.random.default_rng(0)
    n_steps, n_envs = 12, 3
    rewards = rng.normal(size=(n_steps, n_envs)).astype(np.float32)
    values = rng.normal(size=(n_steps, n_envs)).astype(np.float32)
    primitive_steps = rng.integers(1, 5, size=(n_steps, n_envs))
    discounts = (0.97**primitive_steps).astype(np.float32)
    episode_starts = (rng.random((n_steps, n_envs)) < 0.2).astype(np.float32)
    last_values = rng.normal(size=n_envs).astype(np.float32)
    dones = np.array([True, False, False])
    advantages, returns = semi_mdp_gae(rewards, values, episode_starts, discounts, last_values, dones, gae_lambda=1.0)
    vs, pg_advantages = semi_mdp_vtrace(
        rewards, values, episode_starts, discounts, last_values, dones, log_rhos=np.zeros((n_steps, n_envs))
    )
    np.testing.assert_allclose(vs, returns, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(pg_advantages, advantages, rtol=1e-4, atol=1e-5)


def test_vtrace_truncates_importance_weights():
    # A huge weight is cut at rho_bar in the TD error and at c_bar in the trace
    rewards = np.array([[1.0], [1.0]], dtype=np.float32)
    values = np.zeros((2, 1), dtype=np.float32)
    kwargs = dict(
        episode_starts=np.zeros((2, 1), dtype=np.float32),
        discounts=np.full((2, 1), 0.5, dtype=np.float32),
        last_values=np.zeros(1, dtype=np.float32),
        dones=np.array([True]),
        log_rhos=np.log(np.array([[100.0], [100.0]])),
    )
    vs, _ = semi_mdp_vtrace(rewards, values, rho_bar=2.0, c_bar=1.0, **kwargs)
    # vs1 = 0 + 2 * 1 = 2; vs0 = 0 + 2 * (1 + 0.5 * 0) + 0.5 * 1 * (2 - 0) = 3
    np.testing.assert_allclose(vs.ravel(), [3.0, 2.0])
    with pytest.raises(ValueError, match="rho_bar must be a float > 0"):
        semi_mdp_vtrace(rewards, values, rho_bar=0.0, **kwargs)


# ---------------------------------------------------------------------------------------------------- actors, learner
def _model(**kwargs):
    options = dict(n_actors=2, envs_per_actor=4, max_skip=3, target_skip_ratio=0.5, seed=0, device="cpu")
    options.update(kwargs)
    return LazyIMPALA("MlpPolicy", "CartPole-v1", **options)


def test_rollout_worker_trajectories_and_int8_actor():
    model = _model(env_kwargs=dict(max_episode_steps=6))
    worker = model.rollout_worker(seed=1)
    assert any(isinstance(m, th.ao.nn.quantized.dynamic.Linear) for m in worker.acting_policy.modules())
    assert not any(isinstance(m, th.ao.nn.quantized.dynamic.Linear) for m in model.policy.modules())
    rollout = worker.rollout()
    assert rollout["observations"].shape == (5, 4, 4)
    assert rollout["actions"].shape == (5, 4, 2)
    assert rollout["primitive_steps"].shape == (5, 4)
    assert np.all((rollout["primitive_steps"] >= 1) & (rollout["primitive_steps"] <= 4))
    # the skip lengths k the actions asked for bound the steps run; a repeat cut by the 6-step limit runs fewer
    assert np.all(rollout["primitive_steps"] <= rollout["actions"][..., 0] + 1)
    assert rollout["primitive_step_count"] == rollout["primitive_steps"].sum()
    assert rollout["episode_starts"][0].tolist() == [1.0] * 4
    # 5 decisions of up to 4 steps in 6-step episodes: truncations happen, each with its last observation
    assert len(rollout["truncation_index"]) > 0
    assert rollout["truncation_observations"].shape == (len(rollout["truncation_index"]), 4)
    assert all(episode["l"] == 6 for episode in rollout["episodes"])
    # new weights are loaded only when their version changes
    state = {name: tensor + 1.0 for name, tensor in model.policy.state_dict().items()}
    worker.rollout([state], version=worker.policy_version)
    assert th.allclose(worker.policy.value_net.bias, model.policy.value_net.bias)
    worker.rollout([state], version=worker.policy_version + 1)
    assert th.allclose(worker.policy.value_net.bias, model.policy.value_net.bias + 1.0)


def test_learner_step_counts_and_multiplier():
    model = _model(quantize_actors=False, alpha_update_interval=1)
    model._setup_learn(10_000, None, True, "test", False)
    worker = model.rollout_worker(seed=3)
    rollouts = [worker.rollout() for _ in range(8)]  # 8 x 4 trajectories of 5 decisions
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.train(rollouts)
    assert model.num_timesteps == sum(int(r["primitive_steps"].sum()) for r in rollouts)
    assert model.num_decisions == 8 * 4 * 5
    assert model._n_gradient_steps == 1
    assert any(not th.equal(a, b) for a, b in zip(before, model.policy.parameters(), strict=True))
    # The multiplier adjusted once on the deployed skip ratio of the consumed decisions
    deployed = np.concatenate([r["deployed_skips"].ravel() + 1 for r in rollouts])
    measured = (deployed.sum() - deployed.size) / deployed.sum()
    assert model.lagrangian_callback.n_adjustments == 1
    assert model.lagrangian_callback.last_skip_ratio == pytest.approx(measured)


def test_clipped_surrogate_reuses_the_batch_against_the_behaviour_policy():
    model = _model(quantize_actors=False, alpha_update_interval=1, n_epochs=3, clip_range=0.1, learning_rate=0.02)
    model._setup_learn(10_000, None, True, "test", False)
    worker = model.rollout_worker(seed=3)
    rollouts = [worker.rollout() for _ in range(8)]
    model.train(rollouts)
    # One learner step of three gradient steps, one adjustment of the multiplier per learner step
    assert (model._n_updates, model._n_gradient_steps) == (1, 3)
    assert model.lagrangian_callback.n_adjustments == 1
    # The first pass is on-policy (ratio 1, nothing clipped); the later ones moved pi away from mu, which the
    # clip reports: a loss that ignored the behaviour log-probs (or recomputed them each pass) would report 0
    clip_fraction = model.logger.name_to_value["train/clip_fraction"]
    assert 0.0 < clip_fraction <= 1.0
    # The trajectories carry the behaviour log-probs of each factor
    assert rollouts[0]["behaviour_skip_log_probs"].shape == rollouts[0]["behaviour_action_log_probs"].shape == (5, 4)
    assert np.all(rollouts[0]["behaviour_skip_log_probs"] <= 0.0)


class DictTargetEnv(TargetEnv):
    """TargetEnv with its observation in a Dict (for MultiInputPolicy)."""

    def __init__(self) -> None:
        super().__init__()
        self.observation_space = spaces.Dict({"x": self.observation_space})

    def reset(self, **kwargs):
        obs, info = super().reset(**kwargs)
        return {"x": obs}, info

    def step(self, action):
        obs, *rest = super().step(action)
        return {"x": obs}, *rest


@pytest.mark.parametrize("policy, env", [("CnnPolicy", ImageEnv), ("MultiInputPolicy", DictTargetEnv)])
def test_image_and_dict_observations(policy, env):
    model = LazyIMPALA(
        policy, env, n_actors=1, envs_per_actor=3, unroll_length=8, max_skip=2, target_skip_ratio=0.3, device="cpu"
    )
    model._setup_learn(10_000, None, True, "test", False)
    worker = model.rollout_worker(seed=0)
    rollouts = [worker.rollout() for _ in range(2)]
    # episodes of 20 (ImageEnv) or 50 (TargetEnv) steps: the image rollouts end in truncations, transposed like the rest
    if policy == "CnnPolicy":
        assert rollouts[0]["observations"].shape == (8, 3, 1, 36, 36)
        assert any(len(r["truncation_index"]) for r in rollouts)
    else:
        assert rollouts[0]["observations"]["x"].shape == (8, 3, 1)
    model.train(rollouts)
    assert model._n_gradient_steps == 1 and model.num_decisions == 2 * 3 * 8


def test_default_multiplier_cadence_is_derived_from_the_batch():
    # one adjustment per 2048 * (1 - eps) decisions consumed: 1024 / (32 * 5) -> 6 learner steps at eps 0.5
    assert _model(batch_size=32).lagrangian_callback.update_interval == 6
    assert _model(batch_size=8, unroll_length=4, max_skip=9, target_skip_ratio=0.8).lagrangian_callback.update_interval == 13
    assert _model(batch_size=512, unroll_length=20).lagrangian_callback.update_interval == 1


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(n_actors=0), "n_actors must be"),
        (dict(unroll_length=0), "unroll_length must be"),
        (dict(vtrace_rho_bar=-1.0), "vtrace_rho_bar must be"),
        (dict(n_epochs=0), "n_epochs must be"),
        (dict(clip_range=0.0), "clip_range must be"),
        (dict(target_skip_ratio=0.9, max_skip=3), "target_skip_ratio must be"),
    ],
)
def test_bad_arguments_are_named(kwargs, message):
    with pytest.raises(ValueError, match=message):
        _model(**kwargs)


def test_env_object_is_refused():
    import gymnasium as gym

    with pytest.raises(TypeError, match="env must be an env id or a callable"):
        LazyIMPALA("MlpPolicy", gym.make("CartPole-v1"))


def test_package_imports_without_ray():
    code = (
        "import sys; sys.modules['ray'] = None\n"
        "import sb3_lazyact\n"
        "from sb3_lazyact.impala import LazyIMPALA\n"
        "model = LazyIMPALA('MlpPolicy', 'CartPole-v1', max_skip=2, device='cpu')\n"
        "try:\n"
        "    model.learn(100)\n"
        "except ImportError as error:\n"
        "    assert 'sb3-lazyact[distributed]' in str(error), error\n"
        "    print('refused')\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "refused" in result.stdout


def test_from_ppo_acts_as_the_ppo():
    ppo = PPO("MlpPolicy", "CartPole-v1", seed=0, device="cpu")
    model = LazyIMPALA.from_ppo(ppo, "CartPole-v1", max_skip=3, target_skip_ratio=0.5, device="cpu")
    obs = np.random.default_rng(0).normal(size=(16, 4)).astype(np.float32)
    lazy_actions, _ = model.predict(obs, deterministic=True)
    ppo_actions, _ = ppo.predict(obs, deterministic=True)
    np.testing.assert_array_equal(lazy_actions[:, 1], ppo_actions)
    assert model.gamma == ppo.gamma


def test_learn_leaves_no_ray_process_behind():
    if ray.is_initialized():
        pytest.skip("a Ray instance is already running in this process")
    psutil = pytest.importorskip("psutil")
    model = _model(batch_size=8)
    model.learn(500)
    assert not ray.is_initialized()
    leftover = [p.name() for p in psutil.Process().children(recursive=True) if p.is_running() and p.status() != "zombie"]
    assert leftover == []


def test_cli_eval_and_export_take_a_lazy_impala_zip(tmp_path, capsys):
    from sb3_lazyact import LazyPPO, export_lazy_actor
    from sb3_lazyact.__main__ import main

    model = _model()
    model.save(tmp_path / "impala")
    assert main(["eval", str(tmp_path / "impala.zip"), "--env", "CartPole-v1", "--episodes", "2"]) == 0
    assert "| LazyIMPALA |" in capsys.readouterr().out
    with pytest.raises(ValueError, match="is a LazyIMPALA model: load it with"):
        LazyPPO.load(tmp_path / "impala.zip")
    path = export_lazy_actor(model, tmp_path / "actor.pt", format="torchscript")
    actor = th.jit.load(str(path))
    skip, action = actor(th.zeros((2, 4)))
    expected = model.predict(np.zeros((2, 4), dtype=np.float32), deterministic=True)[0]
    np.testing.assert_array_equal(skip.numpy(), expected[:, 0])
    np.testing.assert_array_equal(action.numpy().reshape(-1), expected[:, 1])


# ---------------------------------------------------------------------------------------------------- Ray
@pytest.fixture(scope="module")
def local_ray():
    started = not ray.is_initialized()
    if started:
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    if started:
        ray.shutdown()


class KillActor(BaseCallback):
    """Kills actor 0 (as a crash would) at the given learner step."""

    def __init__(self, at_step: int) -> None:
        super().__init__()
        self.at_step = at_step
        self.killed = False

    def _on_step(self) -> bool:
        if self.n_calls == self.at_step:
            ray.kill(self.model.actors[0], no_restart=True)
            self.killed = True
        return True


def test_ray_smoke_run_save_load_resume(local_ray, tmp_path):
    model = _model(batch_size=8, alpha_update_interval=2)
    model.learn(1_500)
    assert model.num_timesteps >= 1_500
    assert model.actors == []  # stopped at the end of learn
    assert model.lagrangian_callback.n_adjustments >= 1
    model.lagrangian_callback.alpha = 0.37  # a state to find again
    model.save(tmp_path / "impala")
    loaded = LazyIMPALA.load(tmp_path / "impala", device="cpu")
    assert loaded.alpha == pytest.approx(0.37)
    for name in ("num_timesteps", "_num_decisions", "_n_gradient_steps", "_n_updates", "actor_restarts"):
        assert getattr(loaded, name) == getattr(model, name), name
    assert loaded.lagrangian_callback.n_adjustments == model.lagrangian_callback.n_adjustments
    obs = np.zeros((3, 4), dtype=np.float32)
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    steps_before = loaded.num_timesteps
    loaded.learn(500, reset_num_timesteps=False)
    assert loaded.num_timesteps >= steps_before + 500
    assert loaded._n_updates > model._n_updates
    result = evaluate_lazy_policy(loaded, "CartPole-v1", n_eval_episodes=2, count_flops=False)
    assert 0.0 <= result["skip_ratio"] < 1.0


def test_killed_actor_is_replaced(local_ray):
    model = _model(batch_size=8)
    killer = KillActor(at_step=3)
    model.learn(3_000, callback=killer)
    assert killer.killed
    assert model.actor_restarts >= 1
    # the learner consumed the budget, rounded up to one batch: at most (8 + 4) trajectories of 5 decisions x 4 steps
    assert 3_000 <= model.num_timesteps < 3_000 + 12 * 5 * 4


# ---------------------------------------------------------------------------------------------------- learning (slow)
# rl-zoo-style per-task PPO-level settings for CartPole-v1 (learning rate, epochs, clipping, advantage
# normalisation: the clipped surrogate on V-trace advantages, 4 passes per batch); no skip or multiplier knob is set.
# IMPALA's single unclipped step per batch (n_epochs=1, clip_range=None) oscillated between 100 and 490 on CartPole
# and ended under 450 on most seeds (exploration, see the README's "Scaling out"). The budget is 750k primitive
# steps: at eps 0.5 the learner consumes about twice the primitive steps per update, and 250k left it at 162
CARTPOLE_IMPALA = dict(learning_rate=LinearSchedule(1e-3, 0.0, 1.0), n_epochs=4, clip_range=0.2, normalize_advantage=True)
CARTPOLE_TIMESTEPS = 750_000


@pytest.mark.slow
@pytest.mark.parametrize("max_skip, target", [(9, 0.5), (0, 0.0)])
def test_lazy_impala_learns_cartpole_with_two_ray_actors(max_skip, target):
    model = LazyIMPALA(
        "MlpPolicy",
        "CartPole-v1",
        n_actors=2,
        max_skip=max_skip,
        target_skip_ratio=target,
        seed=0,
        device="cpu",
        **CARTPOLE_IMPALA,
    )
    model.learn(CARTPOLE_TIMESTEPS)
    result = evaluate_lazy_policy(model, "CartPole-v1", n_eval_episodes=10, count_flops=False)
    assert result["mean_reward"] >= 450, result
    if target > 0:
        assert result["skip_ratio"] >= target - 0.03, result
    else:
        assert result["skip_ratio"] == 0.0
