"""LazyMAPPO as an SB3 algorithm: callbacks, TensorBoard, progress bar, save / load / resume, seeding, CnnPolicy,
worker processes."""

import os
from pathlib import Path

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, CheckpointCallback
from stable_baselines3.common.torch_layers import NatureCNN

from sb3_lazyact import LazyMAPPO, LazyPPO, export_lazy_actor
from sb3_lazyact.mappo import evaluate_lazy_mappo
from sb3_lazyact.mappo.policies import LazyMAPPOCnnPolicy
from sb3_lazyact.mappo.vec_env import ParallelEnvPool, SubprocParallelEnvPool
from tests.envs import ImageParallelEnv
from tests.test_mappo import TargetMatchEnv, force_skip, make_model


def env_fn() -> TargetMatchEnv:
    return TargetMatchEnv(die_agent=None, max_steps=12)


class StepRecorder(BaseCallback):
    """Counts ``_on_step`` calls and records alpha and the counters at each."""

    def __init__(self) -> None:
        super().__init__()
        self.calls = 0
        self.alpha_at: dict[int, float] = {}

    def _on_step(self) -> bool:
        self.calls += 1
        self.alpha_at[self.model.num_timesteps] = self.model.alpha
        return True


def constrained_model(**kwargs) -> LazyMAPPO:
    params = dict(
        env_kwargs=dict(die_agent=None, max_steps=12),
        n_envs=2,
        n_steps=4,
        target_skip_ratio=0.6,
        alpha_lr=1.0,
        alpha_update_interval=1,
        # the default measure, with one evaluation episode before every adjustment (the default budget, 10 % of the
        # steps trained, would play one every few of these short rollouts)
        alpha_eval_episodes=1,
    )
    params.update(kwargs)
    model = make_model(**params)
    force_skip(model, 0)  # skips nothing: alpha rises at every adjustment
    return model


def counters(model: LazyMAPPO) -> tuple:
    return (model.num_timesteps, model.num_decisions, model._n_gradient_steps, model._n_updates, model.alpha)


def test_checkpoint_callback_progress_bar_tensorboard_and_resume_from_the_checkpoint(tmp_path, capsys):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    model = constrained_model(tensorboard_log=str(tmp_path / "tb"))
    recorder = StepRecorder()
    checkpoint = CheckpointCallback(save_freq=10, save_path=str(tmp_path / "checkpoints"), name_prefix="lazy")
    model.learn(80, callback=CallbackList([checkpoint, recorder]), progress_bar=True)
    # one _on_step per primitive step of the vectorised env (num_timesteps counts n_envs per step)
    assert recorder.calls == model.num_timesteps // model.n_envs
    assert model.alpha > 0.0
    # TensorBoard has SB3's keys and the lazyact ones
    (run,) = (tmp_path / "tb").iterdir()
    events = EventAccumulator(str(run))
    events.Reload()
    tags = set(events.Tags()["scalars"])
    assert {"lazyact/alpha", "lazyact/skip_ratio", "lazyact/decisions", "rollout/ep_rew_mean", "train/value_loss"} <= tags
    assert {"time/fps", "train/learning_rate"} <= tags
    # the progress bar ran (rich writes it to the terminal)
    assert "80" in capsys.readouterr().out
    # each checkpoint holds alpha and the counters of its time
    saved = sorted(Path(tmp_path / "checkpoints").glob("lazy_*_steps.zip"), key=lambda path: int(path.stem.split("_")[1]))
    assert len(saved) == recorder.calls // 10
    last = saved[-1]
    steps = int(last.stem.split("_")[1])
    loaded = LazyMAPPO.load(last, env_fn)
    assert loaded.num_timesteps == steps
    assert loaded.alpha == recorder.alpha_at[steps]
    # the final model saved and loaded keeps alpha, the multiplier's state and every counter
    model.save(tmp_path / "final.zip")
    loaded = LazyMAPPO.load(tmp_path / "final.zip", env_fn)
    assert counters(loaded) == counters(model)
    assert loaded.lagrangian_callback.n_adjustments == model.lagrangian_callback.n_adjustments
    assert loaded.lagrangian_callback.window_steps == model.lagrangian_callback.window_steps
    # resuming counts on from there
    before = counters(loaded)
    loaded.learn(20, reset_num_timesteps=False)
    assert loaded.num_timesteps >= before[0] + 20
    assert loaded.num_decisions > before[1] and loaded._n_gradient_steps > before[2] and loaded.alpha > before[4]


def test_learn_resumed_with_reset_num_timesteps_false_is_one_uninterrupted_run():
    # at constant learning rates (lr_decay=False; skip_lr_decay is off by default): with a decay each learn() call
    # anneals the rates over the end of its own budget (as an SB3 learning-rate schedule follows each call's
    # progress), so a split run and a whole one differ by their rates (tests/test_mappo_pretraining.py)
    split = constrained_model(max_skip=2, seed=3, lr_decay=False)
    split.learn(30)
    split.learn(30, reset_num_timesteps=False)
    whole = constrained_model(max_skip=2, seed=3, lr_decay=False)
    whole.learn(split.num_timesteps)
    assert counters(whole) == counters(split)
    for a, b in zip(whole.policy.parameters(), split.policy.parameters(), strict=True):
        assert th.equal(a, b)
    # pending decisions carried on, not restarted
    assert {agent: p.start_time for agent, p in whole._pending[0].items()} == {
        agent: p.start_time for agent, p in split._pending[0].items()
    }


def test_set_random_seed_makes_training_reproducible_and_get_parameters_is_sb3s():
    def train(seed: int) -> dict:
        # the same initial weights (seed 5), then the sampling and the env resets seeded by set_random_seed
        model = make_model(env_kwargs=dict(die_agent=None, max_steps=12), n_envs=2, n_steps=4, seed=5)
        model.set_random_seed(seed)
        model.learn(40)
        return model.get_parameters()

    first, second, other = train(7), train(7), train(8)
    assert set(first) == {"policy", "policy.optimizer"}
    for name, tensor in first["policy"].items():
        assert th.equal(tensor, second["policy"][name]), name
    assert not all(th.equal(tensor, other["policy"][name]) for name, tensor in first["policy"].items())


def test_load_refuses_a_lazy_ppo_zip(tmp_path):
    LazyPPO("MlpPolicy", "CartPole-v1", max_skip=2, n_steps=16, batch_size=16).save(tmp_path / "lazy_ppo.zip")
    with pytest.raises(ValueError, match=r"lazy_ppo\.zip.* is not a LazyMAPPO file.*LazyActorCriticPolicy.*LazyPPO\.load"):
        LazyMAPPO.load(tmp_path / "lazy_ppo.zip", env_fn)


def test_callbacks_that_do_not_apply_are_refused():
    from stable_baselines3.common.callbacks import EvalCallback
    from stable_baselines3.common.env_util import make_vec_env

    model = make_model()
    with pytest.raises(TypeError, match=r"EvalCallback.*evaluate_lazy_mappo"):
        model.learn(10, callback=EvalCallback(make_vec_env("CartPole-v1")))
    with pytest.raises(ValueError, match=r"LagrangianCallback.*own multiplier"):
        model.learn(10, callback=[model.lagrangian_callback])
    # found inside nested CallbackLists too (sb3_lazyact.common.training.walk_callbacks)
    with pytest.raises(ValueError, match=r"LagrangianCallback.*own multiplier"):
        model.learn(10, callback=CallbackList([CallbackList([model.lagrangian_callback])]))
    assert model.num_timesteps == 0


def test_tensorboard_run_is_named_after_the_algorithm_and_counters_restart_with_learn(tmp_path):
    model = make_model(tensorboard_log=str(tmp_path)).learn(8)
    make_model(tensorboard_log=str(tmp_path)).learn(8, tb_log_name="spread")
    assert sorted(path.name for path in tmp_path.iterdir()) == ["LazyMAPPO_1", "spread_1"]
    first = model.num_decisions
    model.learn(8, reset_num_timesteps=False)
    resumed = model.num_decisions
    model.learn(8)
    assert 0 < first < resumed and model.num_decisions < resumed


def test_cnn_policy_trains_on_an_image_parallel_env_and_deploys(tmp_path):
    image_env = lambda: ImageParallelEnv(n_agents=3, size=40, channels=3)  # noqa: E731
    model = LazyMAPPO(
        "CnnPolicy",
        image_env,
        n_envs=2,
        max_skip=2,
        target_skip_ratio=0.3,
        n_steps=6,
        batch_size=32,
        n_epochs=2,
        seed=0,
        policy_kwargs=dict(
            features_extractor_kwargs=dict(features_dim=64), critic_features_extractor_kwargs=dict(cnn_output_dim=32)
        ),
    )
    assert isinstance(model.policy, LazyMAPPOCnnPolicy)
    assert isinstance(model.policy.features_extractor, NatureCNN) and model.policy.features_dim == 64
    # channel-last images reach the networks channel-first; the fallback state stacks the agents' images
    assert model.observation_space.shape == (3, 40, 40)
    critic_space = model.policy.critic_observation_space
    assert critic_space["state"].shape == (9, 40, 40)
    extractors = model.policy.critic_features_extractor.extractors
    assert isinstance(extractors["state"], NatureCNN) and isinstance(extractors["observation"], NatureCNN)
    before = [p.clone() for p in model.policy.features_extractor.parameters()]
    model.learn(60)
    assert not all(th.equal(a, b) for a, b in zip(before, model.policy.features_extractor.parameters(), strict=True))
    data = model.rollout_buffer.data
    assert data["observations"].dtype == np.uint8 and data["observations"].shape[1:] == (3, 40, 40)
    result = evaluate_lazy_mappo(model, image_env, n_eval_episodes=1)
    assert result["agent_steps"] == 3 * 12 and result["flops_per_inference"] > 0
    # the exported actor decides as the policy does
    path = export_lazy_actor(model, tmp_path / "actor.pt", format="torchscript")
    actor = th.jit.load(str(path))
    observations = th.as_tensor(np.stack([model.env.actor_obs(ImageParallelEnv()._image(i)) for i in range(3)]))
    skips, actions = actor(observations)
    flat = model.policy.decide(observations, deterministic=True)
    assert skips.tolist() == flat[:, 0].long().tolist() and actions.tolist() == flat[:, 1].long().tolist()


def test_env_copies_in_worker_processes_give_the_in_process_rollout():
    in_process = make_model(env_kwargs=dict(die_agent="agent_2", die_step=5, max_steps=9), n_envs=4, n_steps=6)
    in_process.collect_rollouts()
    workers = make_model(env_kwargs=dict(die_agent="agent_2", die_step=5, max_steps=9), n_envs=4, n_steps=6, num_workers=2)
    try:
        assert isinstance(workers.env, SubprocParallelEnvPool) and isinstance(in_process.env, ParallelEnvPool)
        assert len(workers.env.processes) == 2
        assert all(process.is_alive() and process.pid != os.getpid() for process in workers.env.processes)
        workers.collect_rollouts()
        for name in ("rewards", "primitive_steps", "dones", "env_indices", "agent_indices", "start_times", "actions"):
            np.testing.assert_array_equal(workers.rollout_buffer.data[name], in_process.rollout_buffer.data[name])
        assert workers.num_timesteps == in_process.num_timesteps
        workers.learn(40)
        assert workers.num_timesteps >= 40
    finally:
        workers.env.close()
    assert not any(process.is_alive() for process in workers.env.processes)
    with pytest.raises(ValueError, match=r"num_workers must be at most n_envs=2.*got 3"):
        make_model(n_envs=2, num_workers=3)
    with pytest.raises(ValueError, match=r"num_workers must be .*got -1"):
        make_model(num_workers=-1)
