"""LazyMAPPO's unconstrained pre-training (``pretrain_fraction``): MAPPO with the same code for the first part of the
first learn() budget, then the constrained phase; its count survives save, load and resumed learning."""

import json
import zipfile

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback

from sb3_lazyact import LazyMAPPO
from sb3_lazyact.common.semi_mdp import rollout_without_skipping
from sb3_lazyact.mappo.mappo import MAPPO_LR_DECAY
from tests.test_lazy_ppo import StopAt
from tests.test_mappo import TargetMatchEnv, force_skip, make_model


class RolloutLog(BaseCallback):
    """What each rollout held (logged at its end, before its train()); stops training at ``stop_at`` steps."""

    def __init__(self, stop_at: int | None = None) -> None:
        super().__init__()
        self.rows: list[dict] = []
        self.stop_at = stop_at

    def _on_step(self) -> bool:
        return self.stop_at is None or self.model.num_timesteps < self.stop_at

    def _on_rollout_end(self) -> None:
        model = self.model
        self.rows.append(
            dict(
                pretraining=model._rollout_pretraining,
                steps=model.rollout_buffer.data["primitive_steps"].copy(),
                gradient_steps=model._n_gradient_steps,
                window_steps=model.lagrangian_callback.window_steps,
                skip_weight=model.policy.skip_net.weight.detach().clone(),
                skip_bias=model.policy.skip_net.bias.detach().clone(),
                action_weight=model.policy.action_net.weight.detach().clone(),
                alpha=model.alpha,
            )
        )


def long_episode_model(**kwargs) -> LazyMAPPO:
    # two copies of three agents, episodes of 100 steps; 6 decisions of each agent per rollout, 4 epochs of 6
    params = dict(
        env_kwargs=dict(die_agent=None, max_steps=100),
        n_envs=2,
        n_steps=6,
        batch_size=6,
        n_epochs=4,
        target_skip_ratio=0.5,
        alpha_lr=1.0,
        alpha_measure="sampled",
        initial_alpha=0.3,
    )
    params.update(kwargs)
    return make_model(**params)


def test_the_default_pre_trains_half_the_first_budget_at_a_target_and_none_at_zero():
    assert LazyMAPPO("MlpPolicy", TargetMatchEnv, target_skip_ratio=0.4, n_envs=1).pretrain_fraction == 0.5
    assert LazyMAPPO("MlpPolicy", TargetMatchEnv, n_envs=1).pretrain_fraction == 0.0
    given = LazyMAPPO("MlpPolicy", TargetMatchEnv, target_skip_ratio=0.4, pretrain_fraction=0.2, n_envs=1)
    assert given.pretrain_fraction == 0.2


def test_from_mappo_does_not_pre_train_again():
    mappo = make_model(max_skip=0)
    assert LazyMAPPO.from_mappo(mappo, TargetMatchEnv, target_skip_ratio=0.4).pretrain_fraction == 0.0
    assert LazyMAPPO.from_mappo(mappo, TargetMatchEnv, target_skip_ratio=0.4, pretrain_fraction=0.3).pretrain_fraction == 0.3


@pytest.mark.parametrize("value", [1.0, 1.5, -0.1, float("nan"), "half", True])
def test_a_bad_pretrain_fraction_is_refused_by_name(value):
    with pytest.raises(ValueError, match=r"pretrain_fraction must be .*got"):
        LazyMAPPO("MlpPolicy", TargetMatchEnv, target_skip_ratio=0.4, pretrain_fraction=value, n_envs=1)


def test_rollout_without_skipping_inverts_the_conversions_at_the_target():
    assert rollout_without_skipping(60, 8, 0.4) == (100, 5)
    assert rollout_without_skipping(80, 6, 0.2) == (100, 5)
    assert rollout_without_skipping(77, 5, 0.0) == (77, 5)
    assert rollout_without_skipping(1, 1, 0.8) == (5, 1)


def test_the_pre_training_is_mappo_and_the_constrained_phase_starts_after_it():
    model = long_episode_model(pretrain_fraction=0.25)
    force_skip(model, 2)  # a skip head that would skip at every decision
    log = RolloutLog()
    model.learn(96, callback=log)
    pre_steps, pre_epochs = rollout_without_skipping(6, 4, 0.5)
    assert (pre_steps, pre_epochs) == (12, 2)
    first, second = log.rows[0], log.rows[1]
    # the first 24 primitive steps (a quarter of 96): one rollout of 12 steps per copy, k = 0 at every decision
    assert first["pretraining"] and not second["pretraining"]
    assert len(first["steps"]) == 2 * 3 * pre_steps and np.all(first["steps"] == 1)
    # nothing was measured and alpha was held
    assert first["window_steps"] == 0 and first["alpha"] == pytest.approx(0.3) and second["alpha"] == pytest.approx(0.3)
    # MAPPO's epochs: 2 epochs of 72 / 6 mini-batches
    assert second["gradient_steps"] == pre_epochs * 72 // 6
    # the skip head kept its start; the action head's k = 0 column went to every k
    th.testing.assert_close(second["skip_weight"], first["skip_weight"])
    th.testing.assert_close(second["skip_bias"], first["skip_bias"])
    latent_dim = model.policy.action_net.in_features - 3
    trained_column = second["action_weight"][:, latent_dim]
    assert not th.allclose(trained_column, first["action_weight"][:, latent_dim])
    for k in (1, 2):
        th.testing.assert_close(second["action_weight"][:, latent_dim + k], trained_column)
    # then the model skips as its head says and the multiplier measures and moves
    assert np.all(second["steps"] == 3)
    assert all(not row["pretraining"] for row in log.rows[1:])
    assert model._pretrain_timesteps_left == 0
    assert model.lagrangian_callback.n_adjustments >= 1 and model.alpha != pytest.approx(0.3)


def test_the_pre_training_count_is_saved_loaded_and_resumed_and_runs_once(tmp_path):
    model = long_episode_model(pretrain_fraction=0.75)
    # 96 steps: 72 of pre-training, three rollouts of 24; stopped one step into the second rollout
    model.learn(96, callback=RolloutLog(stop_at=26))
    assert model._pretrain_timesteps_left == 72 - 24
    model.save(tmp_path / "m.zip")
    loaded = LazyMAPPO.load(tmp_path / "m.zip", lambda: TargetMatchEnv(die_agent=None, max_steps=100))
    assert loaded.pretrain_fraction == 0.75 and loaded._pretrain_timesteps_left == 48
    log = RolloutLog()
    loaded.learn(96, callback=log, reset_num_timesteps=False)
    assert [row["pretraining"] for row in log.rows[:3]] == [True, True, False]
    assert loaded._pretrain_timesteps_left == 0
    again = RolloutLog()
    loaded.learn(48, callback=again, reset_num_timesteps=False)
    loaded.learn(48, callback=again)  # a new count of steps does not start a new pre-training either
    assert again.rows and not any(row["pretraining"] for row in again.rows)


def test_a_model_saved_before_pre_training_existed_loads_without_it(tmp_path):
    model = long_episode_model(pretrain_fraction=0.0)
    model.learn(24)
    path = tmp_path / "old.zip"
    model.save(path)
    # the file as the previous release wrote it: without the setting and the count
    with zipfile.ZipFile(path) as archive:
        entries = {name: archive.read(name) for name in archive.namelist()}
    data = json.loads(entries["data"])
    del data["pretrain_fraction"], data["_pretrain_timesteps_left"]
    entries["data"] = json.dumps(data).encode()
    with zipfile.ZipFile(path, "w") as archive:
        for name, content in entries.items():
            archive.writestr(name, content)
    loaded = LazyMAPPO.load(path, lambda: TargetMatchEnv(die_agent=None, max_steps=100))
    assert loaded.pretrain_fraction == 0.0 and loaded._pretrain_timesteps_left == 0
    log = RolloutLog()
    loaded.learn(24, callback=log, reset_num_timesteps=False)
    assert not any(row["pretraining"] for row in log.rows)


class PhaseSwitchLog(BaseCallback):
    """The policy's parameters and the optimiser's state when the second rollout starts (after the first train())."""

    def __init__(self) -> None:
        super().__init__()
        self.parameters: dict[str, th.Tensor] | None = None
        self.optimizer_state_size: int | None = None
        self.first_costs: np.ndarray | None = None

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        if self.first_costs is None:
            self.first_costs = self.model.rollout_buffer.data["costs"].copy()

    def _on_rollout_start(self) -> None:
        if self.first_costs is not None and self.parameters is None:
            self.parameters = {name: value.detach().clone() for name, value in self.model.policy.named_parameters()}
            self.optimizer_state_size = len(self.model.policy.optimizer.state)


def test_the_pre_training_is_the_mappo_of_the_same_seed_then_starts_a_fresh_optimiser():
    # the MAPPO's settings (12 steps, 2 epochs) are what the lazy ones (6 decisions, 4 epochs at eps 0.5) convert from
    env_kwargs = dict(die_agent=None, max_steps=100)
    mappo = make_model(max_skip=0, env_kwargs=env_kwargs, n_envs=2, n_steps=12, batch_size=6, n_epochs=2, seed=3)
    initial = {name: value.detach().clone() for name, value in mappo.policy.named_parameters()}
    mappo.learn(24)  # one rollout of 12 steps in each of the 2 copies
    lazy = long_episode_model(pretrain_fraction=0.5, seed=3)
    assert rollout_without_skipping(lazy.n_steps, lazy.n_epochs, lazy.target_skip_ratio) == (12, 2)
    # the lazy model starts as the MAPPO of its seed: the action head's k = 0 column is the MAPPO's only one, on
    # every k
    lazy_initial = dict(lazy.policy.named_parameters())
    latent_dim = mappo.policy.action_net.in_features - 1
    for name, value in initial.items():
        if name == "action_net.weight":
            for k in range(3):
                th.testing.assert_close(lazy_initial[name][:, latent_dim + k], value[:, latent_dim], atol=0.0, rtol=0.0)
            th.testing.assert_close(lazy_initial[name][:, :latent_dim], value[:, :latent_dim], atol=0.0, rtol=0.0)
        elif not name.startswith("skip_net"):
            th.testing.assert_close(lazy_initial[name], value, atol=0.0, rtol=0.0, msg=name)
    # and its random numbers go on as the MAPPO's did (the same seed, the same draws)
    log = PhaseSwitchLog()
    lazy.learn(48, callback=log)  # 24 steps of pre-training, then the constrained phase
    assert log.parameters is not None
    # every decision of the pre-training cost what a MAPPO's does: 1 - 1 * 1 = 0 (cost_type "ratio" at target 0)
    np.testing.assert_array_equal(log.first_costs, 0.0)
    for name, value in mappo.policy.named_parameters():
        if name.startswith("skip_net"):
            continue
        trained = log.parameters[name]
        if name == "action_net.weight":
            trained = trained[:, : value.shape[1]]
        th.testing.assert_close(trained, value.detach(), atol=0.0, rtol=0.0, msg=name)  # to the last bit
    # the switch starts the optimiser afresh, as from_mappo's new model has one
    assert len(mappo.policy.optimizer.state) > 0 and log.optimizer_state_size == 0


def test_a_model_constrained_from_the_first_step_or_without_skipping_is_set_up_as_before():
    # only a model that pre-trains starts from the MAPPO of its seed; the others draw their own networks (the
    # committed results of a MAPPO, and of models constrained from the first step, stay reproducible)
    th.manual_seed(0)
    first_step = make_model(target_skip_ratio=0.5, pretrain_fraction=0.0, seed=None)
    th.manual_seed(0)
    pre_training = make_model(target_skip_ratio=0.5, pretrain_fraction=0.5, seed=None)
    weights = first_step.policy.action_net.weight
    latent_dim = weights.shape[1] - 3
    assert not th.allclose(weights[:, latent_dim], weights[:, latent_dim + 1])
    th.testing.assert_close(
        pre_training.policy.action_net.weight[:, latent_dim], pre_training.policy.action_net.weight[:, latent_dim + 1]
    )
    assert not th.allclose(
        first_step.policy.mlp_extractor.policy_net[0].weight, pre_training.policy.mlp_extractor.policy_net[0].weight
    )


class LearningRateLog(BaseCallback):
    """At each rollout's start (after the previous train()): the learning rate of each group and the progress."""

    def __init__(self) -> None:
        super().__init__()
        self.rows: list[tuple[bool, float, float, float]] = []

    def _on_step(self) -> bool:
        return True

    def _on_rollout_start(self) -> None:
        model = self.model
        other, skip = (group["lr"] for group in model.policy.optimizer.param_groups)
        self.rows.append((model._in_pretraining(), model._current_progress_remaining, other, skip))


def test_the_skip_heads_learning_rate_falls_linearly_to_zero_over_the_constrained_phase_of_each_learn_call():
    assert not long_episode_model().skip_lr_decay  # off by default: LazyMAPPO's skip head learns at a constant rate
    model = long_episode_model(
        pretrain_fraction=0.25, learning_rate=1e-3, skip_lr_scale=2.0, skip_lr_decay=True, lr_decay=False
    )
    log = LearningRateLog()
    model.learn(480, callback=log)
    constrained = [row for row in log.rows[1:] if not row[0]]
    pretraining = [row for row in log.rows[1:] if row[0]]
    assert pretraining and len(constrained) >= 10
    # the rest of the network keeps its rate; the skip head its full scaled rate in the pre-training
    assert all(other == pytest.approx(1e-3) for _, _, other, _ in log.rows)
    assert all(skip == pytest.approx(2e-3) for _, _, _, skip in pretraining)
    # then 2e-3 * progress / progress at the switch: linear in the progress, to 0 at the end of the call
    start = model._skip_lr_decay_start
    assert start == pytest.approx(0.75, abs=0.05)
    for _, progress, _, skip in constrained:
        assert skip == pytest.approx(2e-3 * progress / start)
    assert constrained[-1][3] < 0.2 * 2e-3
    model.train()  # the last train(), at progress 0
    assert model.policy.optimizer.param_groups[1]["lr"] == pytest.approx(0.0)
    # a resumed call starts its decay from the full rate again
    again = LearningRateLog()
    model.learn(96, callback=again, reset_num_timesteps=False)
    assert again.rows[1][3] == pytest.approx(2e-3 * again.rows[1][1] / model._skip_lr_decay_start)
    assert again.rows[1][3] > 0.5 * 2e-3


@pytest.mark.parametrize(
    "settings",
    [dict(lr_decay=False), dict(skip_lr_decay=True, lr_decay=True, target_skip_ratio=0.0), dict(target_skip_ratio=0.0)],
)
def test_without_a_decay_or_at_target_zero_every_group_keeps_its_rate(settings):
    model = long_episode_model(pretrain_fraction=0.0, learning_rate=1e-3, skip_lr_scale=2.0, **settings)
    log = LearningRateLog()
    model.learn(192, callback=log)
    assert all(other == pytest.approx(1e-3) and skip == pytest.approx(2e-3) for _, _, other, skip in log.rows)
    assert model.skip_lr_factor == model.lr_factor == 1.0


def drop_saved_attribute(path, attribute: str) -> None:
    """Rewrite a saved model's zip without one attribute of its ``data``, as a file from before it existed."""
    with zipfile.ZipFile(path) as archive:
        entries = {name: archive.read(name) for name in archive.namelist()}
    data = json.loads(entries["data"])
    del data[attribute]
    entries["data"] = json.dumps(data).encode()
    with zipfile.ZipFile(path, "w") as archive:
        for name, content in entries.items():
            archive.writestr(name, content)


def test_skip_lr_decay_is_saved_and_a_file_from_before_it_loads_at_a_constant_rate(tmp_path):
    env = lambda: TargetMatchEnv(die_agent=None, max_steps=100)  # noqa: E731
    model = long_episode_model(pretrain_fraction=0.0, skip_lr_decay=False)
    model.learn(24)
    model.save(tmp_path / "off.zip")
    assert LazyMAPPO.load(tmp_path / "off.zip", env).skip_lr_decay == 0.0
    model = long_episode_model(pretrain_fraction=0.0, skip_lr_decay=True)
    model.learn(96, callback=StopAt(48))  # stopped part-way, where the skip head's rate is decayed
    path = tmp_path / "old.zip"
    model.save(path)
    loaded = LazyMAPPO.load(path, env)
    # the decay's start is restored with it, so the loaded skip head learns at the saved (decayed) rate
    assert loaded.skip_lr_decay == 1.0 and loaded._skip_lr_decay_start == model._skip_lr_decay_start
    assert 0.0 < loaded.skip_lr_factor == model.skip_lr_factor < 1.0
    assert [g["lr"] for g in loaded.policy.optimizer.param_groups] == [g["lr"] for g in model.policy.optimizer.param_groups]
    drop_saved_attribute(path, "skip_lr_decay")
    assert LazyMAPPO.load(path, env).skip_lr_decay == 0.0


@pytest.mark.parametrize("value", ["False", None, 1.5, -0.1, float("nan")])
def test_a_bad_skip_lr_decay_is_refused_by_name(value):
    with pytest.raises(ValueError, match=rf"skip_lr_decay must be True, False or a float in \[0, 1\] .*got {value!r}"):
        long_episode_model(skip_lr_decay=value)


def test_lr_decay_anneals_every_groups_rate_over_the_last_fraction_and_multiplies_with_skip_lr_decay():
    assert long_episode_model().lr_decay == MAPPO_LR_DECAY == 0.2  # the last fifth by default
    model = long_episode_model(pretrain_fraction=0.25, learning_rate=1e-3, skip_lr_scale=2.0, lr_decay=0.5, skip_lr_decay=True)
    log = LearningRateLog()
    model.learn(480, callback=log)
    pretraining = [row for row in log.rows[1:] if row[0]]
    constrained = [row for row in log.rows[1:] if not row[0]]
    assert pretraining and len(constrained) >= 10
    # the pre-training is the MAPPO's: full rates
    assert all(other == pytest.approx(1e-3) and skip == pytest.approx(2e-3) for _, _, other, skip in pretraining)
    start = model._skip_lr_decay_start
    for _, progress, other, skip in constrained:
        factor = min(1.0, progress / (0.5 * start))  # constant over the first half of the constrained part
        assert other == pytest.approx(1e-3 * factor)
        assert skip == pytest.approx(2e-3 * factor * progress / start)  # the two decays multiply on the skip head
    assert constrained[0][2] == pytest.approx(1e-3) and constrained[-1][2] < 0.3 * 1e-3
    model.train()  # the last train(), at progress 0
    assert [group["lr"] for group in model.policy.optimizer.param_groups] == pytest.approx([0.0, 0.0])


def test_lr_decay_is_saved_a_file_from_before_it_loads_without_it_and_bad_values_are_refused(tmp_path):
    env = lambda: TargetMatchEnv(die_agent=None, max_steps=100)  # noqa: E731
    model = long_episode_model(pretrain_fraction=0.0, lr_decay=True)
    model.learn(96, callback=StopAt(48))
    path = tmp_path / "decayed.zip"
    model.save(path)
    loaded = LazyMAPPO.load(path, env)
    assert loaded.lr_decay == 1.0 and 0.0 < loaded.lr_factor == model.lr_factor < 1.0
    assert [g["lr"] for g in loaded.policy.optimizer.param_groups] == [g["lr"] for g in model.policy.optimizer.param_groups]
    drop_saved_attribute(path, "lr_decay")
    assert LazyMAPPO.load(path, env).lr_decay == 0.0
    for value in ("True", None, 2.0, float("nan")):
        with pytest.raises(ValueError, match=rf"lr_decay must be True, False or a float in \[0, 1\] .*got {value!r}"):
            long_episode_model(lr_decay=value)
