"""The skip entropy coefficient: either sign, or a schedule of the progress remaining (LazyPPO, LazyMAPPO)."""

import math

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.utils import LinearSchedule

from sb3_lazyact import LazyMAPPO, LazyPPO
from sb3_lazyact.common.validation import check_skip_ent_coef, skip_ent_coef_value
from tests.test_mappo import TargetMatchEnv, make_model

SMALL = dict(max_skip=3, n_steps=64, batch_size=32, n_epochs=2, seed=0)


class RecordingSchedule:
    """A schedule that returns ``value`` and records the progress remaining it was asked at."""

    def __init__(self, value: float) -> None:
        self.value = value
        self.calls: list[float] = []

    def __call__(self, progress_remaining: float) -> float:
        self.calls.append(progress_remaining)
        return self.value


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf"), True, "0.01", None])
def test_a_coefficient_that_is_neither_finite_nor_a_schedule_is_refused(value):
    with pytest.raises(ValueError, match=rf"^skip_ent_coef must be a finite float .*or a schedule.*got {value!r}"):
        check_skip_ent_coef(value)
    with pytest.raises(ValueError, match=r"^skip_ent_coef must be"):
        LazyPPO("MlpPolicy", "CartPole-v1", skip_ent_coef=value)


def test_either_sign_and_a_schedule_are_accepted():
    assert check_skip_ent_coef(-0.03) == -0.03
    assert check_skip_ent_coef(0) == 0.0
    schedule = LinearSchedule(0.0, -0.03, 1.0)
    assert check_skip_ent_coef(schedule) is schedule
    assert skip_ent_coef_value(schedule, 1.0) == 0.0
    assert skip_ent_coef_value(schedule, 0.0) == pytest.approx(-0.03)
    assert skip_ent_coef_value(-0.5, 0.3) == -0.5


def test_a_schedule_is_asked_once_per_update_at_the_progress_remaining():
    schedule = RecordingSchedule(-0.02)
    model = LazyPPO("MlpPolicy", "CartPole-v1", target_skip_ratio=0.5, skip_ent_coef=schedule, **SMALL)
    progress = []
    original_train = model.train

    def train() -> None:
        progress.append(model._current_progress_remaining)
        original_train()

    model.train = train
    model.learn(64 * 4)
    assert len(progress) >= 2
    assert schedule.calls == progress
    assert model.logger.name_to_value["train/skip_ent_coef"] == -0.02


def test_a_schedule_that_returns_a_non_finite_value_stops_training_with_its_name():
    model = LazyPPO("MlpPolicy", "CartPole-v1", target_skip_ratio=0.5, skip_ent_coef=lambda _: math.nan, **SMALL)
    with pytest.raises(ValueError, match=r"the skip_ent_coef schedule .* returned nan at progress remaining"):
        model.learn(64)


def mean_skip_entropy(model: LazyPPO, observations: np.ndarray) -> float:
    with th.no_grad():
        distribution = model.policy.get_distribution(th.as_tensor(observations, dtype=th.float32))
        return float(distribution.skip_distribution.entropy().mean())


@pytest.mark.parametrize("coefficient, direction", [(-0.5, -1.0), (0.5, 1.0)])
def test_the_sign_of_the_coefficient_moves_the_skip_entropy_its_way(coefficient, direction):
    # with the multiplier held at 0 the entropy term is the skip head's only steady gradient: a penalty narrows pi_k
    # from its start, a bonus widens it (a sign error would move both the same way). At eps 0.4 the start is not the
    # uniform pi_k (eps 0.6 with max_skip=3), where the entropy's gradient is zero
    observations = np.random.default_rng(0).uniform(-0.2, 0.2, size=(256, 4))
    model = LazyPPO(
        "MlpPolicy",
        "CartPole-v1",
        target_skip_ratio=0.4,
        alpha_lr=0.0,
        alpha_kp=0.0,
        skip_ent_coef=coefficient,
        learning_rate=3e-3,
        **{**SMALL, "n_epochs": 5},
    )
    before = mean_skip_entropy(model, observations)
    model.learn(64 * 6)
    after = mean_skip_entropy(model, observations)
    assert model.alpha == 0.0
    assert direction * (after - before) > 0.02, (before, after)


def test_save_and_load_keep_the_schedule(tmp_path):
    model = LazyPPO("MlpPolicy", "CartPole-v1", skip_ent_coef=LinearSchedule(0.0, -0.03, 1.0), **SMALL)
    model.learn(64)
    model.save(tmp_path / "lazy_ppo.zip")
    loaded = LazyPPO.load(tmp_path / "lazy_ppo.zip")
    assert repr(loaded.skip_ent_coef) == "LinearSchedule(start=0.0, end=-0.03, end_fraction=1.0)"
    assert loaded.current_skip_ent_coef == model.current_skip_ent_coef

    mappo = make_model(skip_ent_coef=LinearSchedule(0.0, -0.03, 1.0))
    mappo.learn(20)
    mappo.save(str(tmp_path / "mappo.pt"))
    loaded_mappo = LazyMAPPO.load(str(tmp_path / "mappo.pt"), lambda: TargetMatchEnv())
    assert repr(loaded_mappo.skip_ent_coef) == repr(mappo.skip_ent_coef)
    assert loaded_mappo.current_skip_ent_coef == mappo.current_skip_ent_coef
    assert mappo.logger.name_to_value["train/skip_ent_coef"] == mappo.current_skip_ent_coef


def test_from_ppo_anneals_the_skip_entropy_penalty_unless_told_otherwise():
    from stable_baselines3 import PPO

    ppo = PPO("MlpPolicy", "CartPole-v1", n_steps=64, batch_size=32, seed=0)
    model = LazyPPO.from_ppo(ppo, "CartPole-v1", max_skip=3, target_skip_ratio=0.5, seed=0)
    assert repr(model.skip_ent_coef) == "LinearSchedule(start=0.0, end=-0.01, end_fraction=1.0)"
    # no penalty at the start of learn, the full one at its end
    assert model.skip_ent_coef(1.0) == 0.0
    assert model.skip_ent_coef(0.0) == pytest.approx(-0.01)
    model.learn(64)
    assert model.logger.name_to_value["train/skip_ent_coef"] == model.current_skip_ent_coef < 0.0
    assert LazyPPO.from_ppo(ppo, "CartPole-v1", max_skip=3, target_skip_ratio=0.5, skip_ent_coef=0.0).skip_ent_coef == 0.0
    # at target 0 there is no constraint to concentrate pi_k for: no penalty unless asked
    assert LazyPPO.from_ppo(ppo, "CartPole-v1", max_skip=3, target_skip_ratio=0.0).skip_ent_coef == 0.0
    penalised = LazyPPO.from_ppo(ppo, "CartPole-v1", max_skip=3, skip_ent_coef=-0.02)
    assert penalised.target_skip_ratio == 0.0 and penalised.skip_ent_coef == -0.02
    # the constructor keeps no skip entropy term
    assert LazyPPO("MlpPolicy", "CartPole-v1", **SMALL).skip_ent_coef == 0.0
