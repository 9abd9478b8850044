import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback, EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecFrameStack, VecNormalize

from sb3_lazyact import LagrangianCallback, LazyActWrapper, LazyPPO, make_lazy_env, make_lazy_vec_env

from .envs import CountingEnv

SMALL = dict(n_steps=32, batch_size=32, n_epochs=2)


def test_learn_counts_primitive_steps_and_decisions():
    model = LazyPPO("MlpPolicy", "CartPole-v1", max_skip=4, seed=0, **SMALL)
    model.learn(500)
    assert model.num_timesteps >= 500
    # decisions happen in rollouts of n_steps per env; each spans 1..5 primitive steps
    assert model.num_decisions % 32 == 0
    assert model.num_decisions < model.num_timesteps <= 5 * model.num_decisions
    assert model._n_gradient_steps == model._n_updates * 1  # one mini-batch of 32 per epoch


@pytest.mark.parametrize(
    "env_id, policy",
    [("Pendulum-v1", "MlpPolicy"), ("CartPole-v1", "MlpPolicy")],
)
def test_learn_on_box_and_discrete(env_id, policy):
    model = LazyPPO(policy, env_id, max_skip=2, target_skip_ratio=0.3, seed=0, **SMALL)
    model.learn(200)
    obs = model.env.reset()
    action, _ = model.predict(obs, deterministic=True)
    assert action.shape == (1, *model.action_space.shape)
    assert 0 <= action[0, 0] <= 2


@pytest.mark.parametrize("inner", [spaces.MultiDiscrete([2, 3]), spaces.MultiBinary(3)])
def test_learn_on_multi_discrete_and_multi_binary(inner):
    env = gym.wrappers.TimeLimit(CountingEnv(action_space=inner), max_episode_steps=20)
    model = LazyPPO("MlpPolicy", env, max_skip=3, seed=0, **SMALL)
    model.learn(200)
    assert model.num_timesteps >= 200


def test_dict_observations_use_the_dict_buffer():
    class DictObs(gym.ObservationWrapper):
        def __init__(self, env):
            super().__init__(env)
            self.observation_space = spaces.Dict({"state": env.observation_space})

        def observation(self, observation):
            return {"state": observation}

    env = DictObs(gym.make("CartPole-v1"))
    model = LazyPPO("MultiInputPolicy", env, max_skip=2, seed=0, **SMALL)
    model.learn(200)
    assert type(model.rollout_buffer).__name__ == "LazyDictRolloutBuffer"


def test_cnn_policy_on_an_image_env():
    class ImageEnv(gym.Env):
        observation_space = spaces.Box(0, 255, shape=(36, 36, 1), dtype=np.uint8)
        action_space = spaces.Discrete(3)

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            self.t = 0
            return self.observation_space.sample(), {}

        def step(self, action):
            self.t += 1
            return self.observation_space.sample(), float(action == 1), False, self.t >= 10, {}

    model = LazyPPO("CnnPolicy", ImageEnv(), max_skip=3, seed=0, **SMALL)
    model.learn(100)
    assert model.policy.features_extractor.__class__.__name__ == "NatureCNN"


def test_subproc_vec_env_callbacks_progress_bar_and_tensorboard(tmp_path):
    env = make_lazy_vec_env("CartPole-v1", n_envs=2, max_skip=3, gamma=0.99, seed=0, vec_env_cls=SubprocVecEnv)
    eval_env = make_lazy_vec_env("CartPole-v1", n_envs=1, max_skip=3, gamma=0.99, seed=1)
    model = LazyPPO("MlpPolicy", env, max_skip=3, seed=0, tensorboard_log=str(tmp_path / "tb"), **SMALL)
    eval_callback = EvalCallback(eval_env, eval_freq=32, n_eval_episodes=2, log_path=str(tmp_path / "eval"))
    checkpoint = CheckpointCallback(save_freq=32, save_path=str(tmp_path / "ckpt"), name_prefix="lazy")
    model.learn(400, callback=[eval_callback, checkpoint], progress_bar=True)
    env.close()
    assert eval_callback.evaluations_results, "EvalCallback evaluated"
    # Monitor sits inside the LazyAct wrapper: evaluation lengths are primitive steps
    assert np.mean(eval_callback.evaluations_length[-1]) > 5
    checkpoints = sorted((tmp_path / "ckpt").glob("lazy_*.zip"))
    assert checkpoints
    assert LazyPPO.load(checkpoints[-1]).max_skip == 3
    assert list((tmp_path / "tb").rglob("events.out.tfevents.*"))


def test_logger_records_lazyact_keys(tmp_path):
    from stable_baselines3.common.logger import configure

    model = LazyPPO("MlpPolicy", "CartPole-v1", max_skip=3, target_skip_ratio=0.5, seed=0, **SMALL)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(300)
    header = (tmp_path / "progress.csv").read_text().splitlines()[0].split(",")
    for key in ("lazyact/skip_ratio", "lazyact/alpha", "lazyact/decisions", "lazyact/cost_value_loss"):
        assert key in header


def test_constraint_raises_alpha_when_skipping_too_little():
    # A policy that (almost) never skips, a target of 0.5 and an interval of 1 gradient step: alpha must rise
    model = LazyPPO(
        "MlpPolicy",
        "CartPole-v1",
        max_skip=3,
        target_skip_ratio=0.5,
        alpha_lr=0.5,
        alpha_update_interval=1,
        learning_rate=0.0,
        policy_kwargs=dict(initial_no_skip_prob=0.999),
        seed=0,
        **SMALL,
    )
    model.learn(300)
    assert model.lagrangian_callback.n_adjustments >= 2
    assert model.alpha > 0.5


def test_alpha_stays_zero_when_unconstrained():
    model = LazyPPO("MlpPolicy", "CartPole-v1", max_skip=3, target_skip_ratio=0.0, alpha_update_interval=1, seed=0, **SMALL)
    model.learn(300)
    assert model.alpha == 0.0


def test_save_load_keeps_predictions_alpha_and_counters(tmp_path):
    # starting below the target (P(k = 0) = 0.99), so that alpha has risen by the time the model is saved
    model = LazyPPO(
        "MlpPolicy",
        "CartPole-v1",
        max_skip=4,
        target_skip_ratio=0.75,
        alpha_update_interval=2,
        seed=0,
        policy_kwargs=dict(initial_no_skip_prob=0.99),
        **SMALL,
    )
    model.learn(600)
    assert model.alpha > 0
    model.save(tmp_path / "lazy.zip")
    loaded = LazyPPO.load(tmp_path / "lazy.zip", env="CartPole-v1")
    obs = np.random.default_rng(0).uniform(-0.3, 0.3, size=(64, 4)).astype(np.float32)
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
    assert loaded.alpha == model.alpha
    for name in ("num_timesteps", "num_decisions", "_n_updates", "_n_gradient_steps"):
        assert getattr(loaded, name) == getattr(model, name), name
    for name in ("n_adjustments", "window_steps", "window_decisions", "target_skip_ratio", "alpha_lr", "update_interval"):
        assert getattr(loaded.lagrangian_callback, name) == getattr(model.lagrangian_callback, name), name
    # resume: counters carry on
    before = (loaded.num_timesteps, loaded.num_decisions, loaded._n_gradient_steps, loaded.lagrangian_callback.n_adjustments)
    loaded.learn(300, reset_num_timesteps=False)
    assert loaded.num_timesteps >= before[0] + 300
    assert loaded.num_decisions > before[1]
    assert loaded._n_gradient_steps > before[2]
    assert loaded.lagrangian_callback.n_adjustments > before[3]
    # alpha is checked at each rollout start: all but the last train()'s 2 gradient steps were counted
    assert loaded.lagrangian_callback.n_adjustments == (loaded._n_gradient_steps - 2) // 2


def test_resume_matches_an_uninterrupted_run(tmp_path):
    kwargs = dict(max_skip=3, target_skip_ratio=0.5, alpha_update_interval=3, seed=0, **SMALL)
    straight = LazyPPO("MlpPolicy", DummyVecEnv([lambda: make_lazy_env("CartPole-v1", max_skip=3)]), **kwargs)
    straight.learn(640)
    first = LazyPPO("MlpPolicy", DummyVecEnv([lambda: make_lazy_env("CartPole-v1", max_skip=3)]), **kwargs)
    first.learn(320)
    assert first.num_timesteps < straight.num_timesteps
    # Counters of the resumed run continue from where the first call stopped, and the result is the same
    first.learn(640 - first.num_timesteps, reset_num_timesteps=False)
    assert first.num_timesteps == straight.num_timesteps
    assert first.num_decisions == straight.num_decisions
    assert first.alpha == straight.alpha
    for p, q in zip(first.policy.parameters(), straight.policy.parameters(), strict=False):
        th.testing.assert_close(p, q)
    # 2 gradient steps per rollout, fewer than the interval of 3: one adjustment at each rollout start after a train()
    assert first.lagrangian_callback.n_adjustments == (first._n_gradient_steps - 2) // 2


def test_save_load_keeps_the_deployed_skip_rule(tmp_path, monkeypatch):
    # saved with the default rule ("mean", not written into policy_kwargs): loaded with it, not the legacy "mode"
    model = LazyPPO("MlpPolicy", "CartPole-v1", max_skip=4, target_skip_ratio=0.5, seed=0, **SMALL)
    assert model.policy.deterministic_skip == "mean" and "deterministic_skip" not in model.policy_kwargs
    model.save(tmp_path / "lazy.zip")
    assert LazyPPO.load(tmp_path / "lazy.zip").policy.deterministic_skip == "mean"
    # a file from before the rule existed (it lacks lagrangian_scale too) loads with what it was trained with
    monkeypatch.setattr(model, "_excluded_save_params", lambda: [*LazyPPO._excluded_save_params(model), "lagrangian_scale"])
    model.save(tmp_path / "old.zip")
    old = LazyPPO.load(tmp_path / "old.zip")
    assert old.policy.deterministic_skip == "mode"
    assert old.lagrangian_scale == "none"


def test_heads_only_model_saves_and_loads(tmp_path):
    ppo = PPO("MlpPolicy", "CartPole-v1", n_steps=64, batch_size=64, seed=0).learn(64)
    model = LazyPPO.from_ppo(ppo, env="CartPole-v1", max_skip=2, target_skip_ratio=0.3, trainable="heads", **SMALL)
    model.learn(100)
    model.save(tmp_path / "heads.zip")
    loaded = LazyPPO.load(tmp_path / "heads.zip", env="CartPole-v1")
    assert loaded.trainable == "heads"
    assert not any(p.requires_grad for p in loaded.policy.mlp_extractor.parameters())
    loaded.learn(100, reset_num_timesteps=False)


# ---------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "kwargs, error, pattern",
    [
        (dict(max_skip=-1), ValueError, r"max_skip must be an int >= 0.*got -1"),
        (dict(max_skip=2.0), TypeError, r"max_skip must be an int.*got 2.0"),
        (
            dict(target_skip_ratio=0.9),
            ValueError,
            r"target_skip_ratio must be a float in .* = \[0, 0.9\) for max_skip=9, got 0.9",
        ),
        (dict(target_skip_ratio=-0.2), ValueError, r"target_skip_ratio.*got -0.2"),
        (dict(alpha_lr=-0.1), ValueError, r"alpha_lr must be a finite float >= 0.*got -0.1"),
        (dict(alpha_update_interval=0), ValueError, r"alpha_update_interval must be an int >= 1.*got 0"),
        (dict(cost_type="per_step"), ValueError, r"cost_type must be one of \('ratio', 'constant'\), got 'per_step'"),
        (dict(cost_horizon="forever"), ValueError, r"cost_horizon must be one of"),
        (dict(lagrangian_callback="alpha"), TypeError, r"lagrangian_callback must be a LagrangianCallback"),
        (dict(gamma=0.0), ValueError, r"gamma must be a float in \(0, 1\]"),
    ],
)
def test_bad_arguments(kwargs, error, pattern):
    with pytest.raises(error, match=pattern):
        LazyPPO("MlpPolicy", "CartPole-v1", **kwargs)


def test_custom_lagrangian_callback_is_used():
    callback = LagrangianCallback(target_skip_ratio=0.4, alpha_lr=2.0, update_interval=1, initial_alpha=0.7)
    model = LazyPPO("MlpPolicy", "CartPole-v1", max_skip=3, lagrangian_callback=callback, **SMALL)
    assert model.alpha == 0.7 and model.target_skip_ratio == 0.4
    with pytest.raises(ValueError, match="target_skip_ratio"):
        LazyPPO("MlpPolicy", "CartPole-v1", max_skip=0, lagrangian_callback=callback)


def test_unsupported_inner_action_space():
    env = CountingEnv(action_space=spaces.Tuple((spaces.Discrete(2), spaces.Discrete(2))))
    with pytest.raises(TypeError, match="Unsupported inner action space"):
        LazyPPO("MlpPolicy", env)


def test_vec_env_without_the_wrapper_says_how_to_build_one():
    with pytest.raises(ValueError, match=r"not all LazyAct-wrapped.*make_lazy_vec_env"):
        LazyPPO("MlpPolicy", make_vec_env("CartPole-v1", n_envs=2))


def test_vec_env_with_another_max_skip_or_gamma():
    env = make_lazy_vec_env("CartPole-v1", n_envs=2, max_skip=3, gamma=0.99)
    with pytest.raises(ValueError, match=r"max_skip mismatch.*max_skip=9.*\[3\]"):
        LazyPPO("MlpPolicy", env, max_skip=9)
    with pytest.raises(ValueError, match=r"gamma mismatch.*gamma=0.9.*\[0.99\]"):
        LazyPPO("MlpPolicy", env, max_skip=3, gamma=0.9)
    with pytest.raises(ValueError, match="max_skip mismatch"):
        LazyPPO("MlpPolicy", LazyActWrapper(gym.make("CartPole-v1"), max_skip=2), max_skip=3)


def test_reward_normalisation_and_vec_frame_stack_are_rejected():
    env = make_lazy_vec_env("CartPole-v1", n_envs=2, max_skip=3)
    with pytest.raises(ValueError, match=r"VecNormalize\(norm_reward=True\).*norm_reward=False"):
        LazyPPO("MlpPolicy", VecNormalize(env), max_skip=3)
    with pytest.raises(ValueError, match=r"VecFrameStack.*frame_stack=4"):
        LazyPPO("MlpPolicy", VecFrameStack(env, n_stack=2), max_skip=3)
    model = LazyPPO("MlpPolicy", VecNormalize(env, norm_reward=False), max_skip=3, n_steps=8, batch_size=16)
    model.learn(64)
    assert model.num_timesteps >= 64
    with pytest.raises(ValueError, match=r"VecNormalize\(norm_reward=True\)"):
        model.set_env(VecNormalize(make_lazy_vec_env("CartPole-v1", n_envs=2, max_skip=3)))


def test_loading_a_plain_ppo_points_at_from_ppo(tmp_path):
    PPO("MlpPolicy", "CartPole-v1", n_steps=64, batch_size=64).save(tmp_path / "ppo.zip")
    with pytest.raises(ValueError, match=r"not a LazyPPO model.*LazyPPO.from_ppo"):
        LazyPPO.load(tmp_path / "ppo.zip")


def test_loading_with_a_mismatched_env(tmp_path):
    model = LazyPPO("MlpPolicy", "CartPole-v1", max_skip=4, **SMALL)
    model.save(tmp_path / "lazy.zip")
    with pytest.raises(ValueError, match=r"max_skip mismatch.*max_skip=4.*\[2\]"):
        LazyPPO.load(tmp_path / "lazy.zip", env=make_lazy_vec_env("CartPole-v1", max_skip=2))
    with pytest.raises(ValueError, match="observation_space mismatch"):
        LazyPPO.load(tmp_path / "lazy.zip", env="MountainCar-v0")
    with pytest.raises(ValueError, match="action_space mismatch"):
        LazyPPO.load(tmp_path / "lazy.zip", env=CartPoleThreeActions())


class CartPoleThreeActions(gym.Wrapper):
    def __init__(self):
        super().__init__(gym.make("CartPole-v1"))
        self.action_space = spaces.Discrete(3)

    def step(self, action):
        return self.env.step(min(int(action), 1))


def test_training_is_reproducible_with_a_seed():
    a = LazyPPO("MlpPolicy", "CartPole-v1", max_skip=3, seed=3, **SMALL).learn(200)
    b = LazyPPO("MlpPolicy", "CartPole-v1", max_skip=3, seed=3, **SMALL).learn(200)
    for p, q in zip(a.policy.parameters(), b.policy.parameters(), strict=False):
        th.testing.assert_close(p, q)


def test_skip_head_learning_rate_scale():
    model = LazyPPO("MlpPolicy", "CartPole-v1", max_skip=2, learning_rate=1e-3, skip_lr_scale=4.0, **SMALL)
    groups = model.policy.optimizer.param_groups
    skip_ids = {id(p) for p in model.policy.skip_net.parameters()}
    (skip_group,) = [g for g in groups if {id(p) for p in g["params"]} == skip_ids]
    assert skip_group["lr"] == pytest.approx(4e-3)
    assert all(g["lr"] == pytest.approx(1e-3) for g in groups if g is not skip_group)
    model.learn(100)
    assert skip_group["lr"] == pytest.approx(4e-3)
    with pytest.raises(ValueError, match="skip_lr_scale must be a finite float > 0, got 0"):
        LazyPPO("MlpPolicy", "CartPole-v1", skip_lr_scale=0)
    assert not model.skip_lr_decay  # off by default in LazyPPO


class StopAt(BaseCallback):
    """Stops training at ``timesteps`` primitive steps."""

    def __init__(self, timesteps: int) -> None:
        super().__init__()
        self.timesteps = timesteps

    def _on_step(self) -> bool:
        return self.num_timesteps < self.timesteps


def test_skip_lr_decay_anneals_the_skip_heads_rate_over_the_last_fraction_of_each_learn_call_and_refuses_bad_values():
    model = LazyPPO(
        "MlpPolicy",
        "CartPole-v1",
        max_skip=2,
        target_skip_ratio=0.5,
        learning_rate=1e-3,
        skip_lr_scale=4.0,
        skip_lr_decay=True,
        **SMALL,
    )
    skip_group = model.policy.optimizer.param_groups[1]
    assert skip_group["skip_head"] and skip_group["lr"] == pytest.approx(4e-3)
    # stopped half-way through the call: the factor is SB3's progress remaining, 1 at the call's start
    model.learn(800, callback=StopAt(400))
    progress = model._current_progress_remaining
    assert model._skip_lr_decay_start == 1.0 and 0.3 < progress < 0.7
    assert model.skip_lr_factor == pytest.approx(progress)
    assert skip_group["lr"] == pytest.approx(4e-3 * progress)
    assert model.policy.optimizer.param_groups[0]["lr"] == pytest.approx(1e-3)
    # over the last quarter only: constant half-way through, then linear to 0 at the call's end
    model = LazyPPO("MlpPolicy", "CartPole-v1", max_skip=2, target_skip_ratio=0.5, skip_lr_decay=0.25, **SMALL)
    assert model.skip_lr_decay == 0.25
    model.learn(800, callback=StopAt(400))
    assert model.skip_lr_factor == 1.0
    for progress, factor in ((0.25, 1.0), (0.1, 0.4), (0.0, 0.0)):
        model._current_progress_remaining = progress
        assert model.skip_lr_factor == pytest.approx(factor)
    assert LazyPPO("MlpPolicy", "CartPole-v1", skip_lr_decay=False).skip_lr_decay == 0.0
    for value in ("yes", None, 2.0):
        with pytest.raises(ValueError, match=rf"skip_lr_decay must be True, False or a float in \[0, 1\] .*got {value!r}"):
            LazyPPO("MlpPolicy", "CartPole-v1", skip_lr_decay=value)
