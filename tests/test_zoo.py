import inspect
import pickle
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("rl_zoo3")

from sb3_lazyact import LazyPPO
from sb3_lazyact.zoo import (
    CONSTRAINT_PENALTY,
    SKIP_RATIO_TOLERANCE,
    constrained_objective,
    convert_lazy_ppo_params,
    lazy_hyperparams,
    sample_lazy_ppo_params,
)

TINY = ["-n", "1500", "--seed", "0", "--num-threads", "1", "--eval-freq", "-1", "-params", "n_envs:2", "n_steps:32"]


def zoo(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    result = subprocess.run([sys.executable, "-m", "sb3_lazyact.zoo", *args], capture_output=True, text=True, timeout=600)
    if check:
        assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return result


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    folder = tmp_path_factory.mktemp("logs")
    zoo("train", "--algo", "lazy_ppo", "--env", "CartPole-v1", "-f", str(folder), *TINY)
    return folder


def test_train_saves_in_rl_zoo_layout_and_loads_as_lazy_ppo(trained):
    run = trained / "lazy_ppo" / "CartPole-v1_1"
    assert (run / "CartPole-v1.zip").exists()
    assert (run / "CartPole-v1" / "config.yml").exists()
    model = LazyPPO.load(run / "CartPole-v1.zip")
    assert model.max_skip == 9 and model.target_skip_ratio == 0.8 and model.gamma == 0.98
    assert model.num_timesteps >= 1500
    # the env rl-zoo built was LazyAct-wrapped with Monitor inside: monitor files count primitive steps
    lengths = np.loadtxt(run / "0.monitor.csv", delimiter=",", skiprows=2, usecols=1, ndmin=1)
    assert lengths.sum() > 0


def test_enjoy_runs_without_a_screen(trained):
    result = zoo("enjoy", "--algo", "lazy_ppo", "--env", "CartPole-v1", "-f", str(trained), "-n", "100", "--no-render")
    assert "Mean reward" in result.stdout or "Episode Reward" in result.stdout


def test_constrained_objective_ranks_a_trial_under_the_target_below_one_at_it():
    at_target = constrained_objective(10.0, skip_ratio=0.8, target_skip_ratio=0.8)
    within_tolerance = constrained_objective(10.0, skip_ratio=0.8 - SKIP_RATIO_TOLERANCE, target_skip_ratio=0.8)
    assert at_target == within_tolerance == 10.0
    # a higher return does not make up for a missed target, and the trials that miss it rank by how far
    just_under = constrained_objective(500.0, skip_ratio=0.76, target_skip_ratio=0.8)
    far_under = constrained_objective(500.0, skip_ratio=0.0, target_skip_ratio=0.8)
    assert far_under < just_under < at_target
    assert just_under == pytest.approx(500.0 - CONSTRAINT_PENALTY * 1.01)
    assert constrained_objective(-1e5, 0.9, 0.8) > constrained_objective(1e5, 0.76, 0.8)
    assert constrained_objective(3.0, 0.0, 0.0) == 3.0  # eps = 0: nothing to meet


def test_two_trial_optimisation_scores_trials_by_the_constrained_objective(tmp_path):
    # the skip head starts at P(k = 0) = 0.99, so after 1000 steps the deployed policy skips (nearly) nothing and
    # misses the 0.8 target: each trial must be scored below CONSTRAINT_PENALTY, not by its return
    result = zoo(
        "train", "--algo", "lazy_ppo", "--env", "CartPole-v1", "-f", str(tmp_path), "-n", "1000", "--seed", "0",
        "--num-threads", "1", "-optimize", "--n-trials", "2", "--n-jobs", "1", "--sampler", "random",
        "--pruner", "none", "--n-evaluations", "1", "--eval-episodes", "2",
        "-params", "policy_kwargs:dict(initial_no_skip_prob=0.99)",
    )  # fmt: skip
    assert "Number of finished trials:  2" in result.stdout
    (report,) = (tmp_path / "lazy_ppo").glob("report_*.pkl")
    with open(report, "rb") as file:
        study = pickle.load(file)
    assert len(study.trials) == 2
    for trial in study.trials:
        assert "alpha_lr" in trial.params and "target_skip_ratio" not in trial.params
        attrs = trial.user_attrs
        assert attrs["target_skip_ratio"] == 0.8 and 0.0 <= attrs["skip_ratio"] < 0.77 and not attrs["constraint_met"]
        assert attrs["mean_reward"] > 0
        assert trial.value == constrained_objective(attrs["mean_reward"], attrs["skip_ratio"], 0.8)
        assert trial.value < -CONSTRAINT_PENALTY
        # one report (--n-evaluations 1, though the rollout runs past the budget), by the same rule, to the pruner
        assert trial.intermediate_values == {1: trial.value}


def test_the_sampler_searches_the_annealed_skip_entropy_penalty_and_its_trials_convert_back():
    optuna = pytest.importorskip("optuna")
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    coefficients = []
    for _ in range(40):
        trial = study.ask()
        params = sample_lazy_ppo_params(trial, n_actions=2, n_envs=1, additional_args={})
        # every sampled key is a LazyPPO argument, and the trial's own parameters convert to the same ones
        assert set(params) <= set(inspect.signature(LazyPPO.__init__).parameters)
        converted = convert_lazy_ppo_params(trial.params)
        assert set(converted) == set(params)
        assert params["batch_size"] <= params["n_steps"] and 0.8 <= params["gae_lambda"] < 1.0
        coefficient = params["skip_ent_coef"]
        if trial.params["skip_entropy"] == "none":
            assert coefficient == 0.0 and converted["skip_ent_coef"] == 0.0
        else:
            # from_ppo's form: no penalty at the start of learn (progress remaining 1), -penalty at its end
            penalty = trial.params["skip_entropy_penalty"]
            assert 1e-3 <= penalty <= 0.1
            assert coefficient(1.0) == 0.0 and coefficient(0.0) == pytest.approx(-penalty)
            assert converted["skip_ent_coef"](0.0) == pytest.approx(-penalty)
        coefficients.append(coefficient)
        study.tell(trial, 0.0)
    assert any(c == 0.0 for c in coefficients if not callable(c)) and any(callable(c) for c in coefficients)
    with pytest.raises(ValueError, match=r"skip_entropy must be 'none' or 'annealed_penalty'.*'bonus'"):
        convert_lazy_ppo_params({"skip_entropy": "bonus"})
    with pytest.raises(ValueError, match="skip_entropy_penalty=None"):
        convert_lazy_ppo_params({"skip_entropy": "annealed_penalty"})


def test_lazy_mappo_refuses_optimize(tmp_path):
    result = zoo("train", "--algo", "lazy_mappo", "--env", "simple_spread_v3", "-f", str(tmp_path), "-optimize", check=False)
    assert result.returncode != 0 and "-optimize is not supported for --algo lazy_mappo" in result.stderr


def test_fine_tune_from_an_rl_zoo_ppo(tmp_path):
    subprocess.run(
        [sys.executable, "-m", "rl_zoo3.train", "--algo", "ppo", "--env", "CartPole-v1", "-n", "1000", "-f", str(tmp_path),
         "--seed", "0", "--num-threads", "1"],
        check=True, capture_output=True, timeout=600,
    )  # fmt: skip
    ppo_zip = tmp_path / "ppo" / "CartPole-v1_1" / "CartPole-v1.zip"
    zoo("train", "--algo", "lazy_ppo", "--env", "CartPole-v1", "-f", str(tmp_path), *TINY, "--pretrained-ppo", str(ppo_zip))
    model = LazyPPO.load(tmp_path / "lazy_ppo" / "CartPole-v1_1" / "CartPole-v1.zip")
    # from_ppo's defaults (the whole network trains) and skip-head start (at the target), not SB3's orthogonal init
    assert model.trainable == "all" and (model.policy.initial_no_skip_prob, model.policy.initial_skip_ratio) != (None, None)


def test_unknown_algo_and_env(tmp_path):
    result = zoo("train", "--algo", "lazy_dqn", "--env", "CartPole-v1", "-f", str(tmp_path), check=False)
    assert result.returncode != 0 and "lazy_dqn" in result.stderr
    result = zoo("train", "--algo", "lazy_ppo", "--env", "CartPol-v1", "-f", str(tmp_path), check=False)
    assert result.returncode != 0 and "CartPol-v1" in result.stderr


def test_frame_stack_goes_inside_the_lazy_wrapper():
    hyperparams = lazy_hyperparams(
        {"env_wrapper": ["stable_baselines3.common.atari_wrappers.AtariWrapper"], "frame_stack": 4, "max_skip": 5}
    )
    assert "frame_stack" not in hyperparams
    assert hyperparams["env_wrapper"] == [
        "stable_baselines3.common.atari_wrappers.AtariWrapper",
        {"sb3_lazyact.common.env_util.stack_frames_last_axis": {"n_stack": 4}},
        {"sb3_lazyact.common.wrappers.LazyActWrapper": {"max_skip": 5, "gamma": 0.99}},
    ]


@pytest.mark.parametrize(
    "hyperparams, pattern",
    [
        ({"vec_env_wrapper": "stable_baselines3.common.vec_env.VecFrameStack"}, "would stack decisions, not frames"),
        ({"normalize": True}, "normalises rewards with one scalar gamma"),
        ({"normalize": "{'norm_obs': True}"}, "normalises rewards"),
        ({"max_skipp": 9}, r"unknown hyperparameter\(s\) \['max_skipp'\] for lazy_ppo"),
    ],
)
def test_configs_that_would_act_on_decisions_or_are_unknown_are_rejected(hyperparams, pattern):
    with pytest.raises(ValueError, match=pattern):
        lazy_hyperparams(hyperparams)
    assert lazy_hyperparams({"normalize": "{'norm_obs': True, 'norm_reward': False}"})


def test_ill_typed_yaml_value_names_the_key(tmp_path):
    result = zoo(
        "train", "--algo", "lazy_ppo", "--env", "CartPole-v1", "-f", str(tmp_path), *TINY, "-params", "max_skip:'nine'",
        check=False,
    )  # fmt: skip
    assert result.returncode != 0 and "max_skip" in result.stderr


def test_sb3_lazyact_command_dispatches_train_to_rl_zoo(tmp_path):
    command = [sys.executable, "-m", "sb3_lazyact", "train", "--algo", "lazy_ppo", "--env", "CartPole-v1"]
    result = subprocess.run(
        [*command, "-f", str(tmp_path), *TINY],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert LazyPPO.load(tmp_path / "lazy_ppo" / "CartPole-v1_1" / "CartPole-v1.zip").max_skip == 9


def test_lazy_mappo_trains_through_the_same_command(tmp_path):
    pytest.importorskip("mpe2")
    from sb3_lazyact.mappo import LazyMAPPO
    from sb3_lazyact.zoo import make_parallel_env_fn

    zoo(
        "train", "--algo", "lazy_mappo", "--env", "simple_spread_v3", "-f", str(tmp_path), "-n", "1000", "--seed", "0",
        "--num-threads", "1", "--verbose", "0", "-params", "n_envs:2", "n_steps:50", "batch_size:100",
    )  # fmt: skip
    run = tmp_path / "lazy_mappo" / "simple_spread_v3_1"
    assert (run / "simple_spread_v3" / "config.yml").exists()
    env_fn = make_parallel_env_fn("simple_spread_v3", {"N": 3, "max_cycles": 25, "continuous_actions": False})
    model = LazyMAPPO.load(str(run / "simple_spread_v3.zip"), env_fn)
    assert model.max_skip == 2 and model.target_skip_ratio == 0.4 and model.num_timesteps >= 1000
    result = zoo("train", "--algo", "lazy_mappo", "--env", "simple_spread_v3", "-f", str(tmp_path), "-params", "max_skipp:2",
                 check=False)  # fmt: skip
    assert result.returncode != 0 and "max_skipp" in result.stderr
    with pytest.raises(ValueError, match="unknown multi-agent env 'no_such_env_v0'"):
        make_parallel_env_fn("no_such_env_v0")


@pytest.mark.parametrize("env_id", ["Acrobot-v1", "LunarLander-v3", "MinAtar/Breakout-v1", "PongNoFrameskip-v4"])
def test_every_config_entry_trains(tmp_path, env_id):
    # PongNoFrameskip-v4 uses the `atari` entry: AtariWrapper and the 4-frame stack inside the LazyActWrapper
    zoo(
        "train", "--algo", "lazy_ppo", "--env", env_id, "-f", str(tmp_path), "-n", "300", "--seed", "0", "--num-threads", "1",
        "--eval-freq", "-1", "-params", "n_envs:2", "n_steps:32", "batch_size:64",
    )  # fmt: skip
    (run,) = (tmp_path / "lazy_ppo").iterdir()
    model = LazyPPO.load(next(run.glob("*.zip")))
    assert model.max_skip == 9 and model.target_skip_ratio == 0.8
    if env_id.startswith("Pong"):
        assert model.observation_space.shape == (4, 84, 84)  # stacked per primitive step, channel-first for the CNN


def test_a_gsde_config_trains_through_the_launcher(tmp_path):
    # rl-zoo's gSDE keys (Pendulum, MountainCarContinuous, PyBullet) are LazyPPO arguments
    config = tmp_path / "lazy_ppo.yml"
    config.write_text(
        "Pendulum-v1:\n  n_envs: 2\n  n_timesteps: 1000\n  policy: 'MlpPolicy'\n  n_steps: 32\n  gamma: 0.9\n  use_sde: True\n"
        "  sde_sample_freq: 4\n  max_skip: 9\n  target_skip_ratio: 0.5\n"
    )
    zoo("train", "--algo", "lazy_ppo", "--env", "Pendulum-v1", "-conf", str(config), "-f", str(tmp_path / "logs"), "-n", "300",
        "--seed", "0", "--num-threads", "1", "--eval-freq", "-1")  # fmt: skip
    (run,) = (tmp_path / "logs" / "lazy_ppo").iterdir()
    model = LazyPPO.load(next(run.glob("*.zip")))
    assert model.use_sde and model.sde_sample_freq == 4 and model.target_skip_ratio == 0.5
