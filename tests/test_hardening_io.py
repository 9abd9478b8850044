"""Hardening of the input/output edges: wrapper actions, evaluation accounting, the command line, the zoo launcher."""

import argparse
import io
import subprocess
import sys
import zipfile
from typing import Any

import numpy as np
import pytest
import yaml
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

import sb3_lazyact.common.evaluation as evaluation_module
from sb3_lazyact import LazyActWrapper, LazyPPO, LazyRunner, evaluate_lazy_policy, make_lazy_vec_env
from sb3_lazyact.__main__ import main
from sb3_lazyact.common.evaluation import per_step_ratio

from .envs import CountingEnv

EPISODE_LENGTH = 19


# --- items 1 and 2: integer inner actions of discrete spaces --------------------------------------------------------


@pytest.mark.parametrize(
    "inner, action, pattern",
    [
        (spaces.Discrete(2), (3, 0.5), r"inner action of Discrete\(2\) must be an integer.*0\.5"),
        (spaces.Discrete(3, start=-1), (0, -0.5), r"Discrete\(3, start=-1\) must be an integer.*-0\.5"),
        (spaces.MultiDiscrete([2, 3]), (1, [1, 1.5]), r"MultiDiscrete\(\[2 3\]\) must be an integer.*1\.5"),
        (spaces.MultiBinary(3), (1, np.array([0.5, 1.0, 0.0])), r"MultiBinary\(3\) must be an integer.*0\.5"),
        (spaces.Discrete(2), np.array([3, 0.5]), r"inner action of Discrete\(2\) must be whole numbers.*0\.5"),
        (spaces.MultiDiscrete([2, 3]), np.array([1.0, 1.0, 1.5]), r"MultiDiscrete\(\[2 3\]\) must be whole.*1\.5"),
        (spaces.MultiBinary(2), np.array([0, 0.5, 1]), r"MultiBinary\(2\) must be whole numbers"),
    ],
)
def test_fractional_inner_action_of_a_discrete_space_is_rejected_not_truncated(inner, action, pattern):
    env = LazyActWrapper(CountingEnv(action_space=inner), max_skip=3)
    env.reset()
    with pytest.raises(ValueError, match=pattern):
        env.step(action)
    assert env.unwrapped.actions == []  # nothing ran


@pytest.mark.parametrize(
    "inner, action, expected",
    [
        (spaces.Discrete(2), (1, np.int64(1)), 1),
        (spaces.Discrete(2), (1, np.array(1)), 1),
        (spaces.Discrete(2), (1, 1.0), 1),  # whole-number floats are integers, as they are for k
        (spaces.MultiDiscrete([2, 3]), (1, np.array([1.0, 2.0])), [1, 2]),
        (spaces.Discrete(3), np.array([1.0, 2.0]), 2),
    ],
)
def test_integer_inner_actions_in_any_numeric_form_are_accepted(inner, action, expected):
    env = LazyActWrapper(CountingEnv(action_space=inner), max_skip=3)
    env.reset()
    env.step(action)
    assert len(env.unwrapped.actions) == 2
    np.testing.assert_array_equal(np.asarray(env.unwrapped.actions[0]), expected)


@pytest.mark.parametrize("inner_action", [np.array([1]), [1], np.array([[1]])])
def test_array_inner_action_of_a_discrete_space_gives_a_clear_value_error(inner_action):
    env = LazyActWrapper(CountingEnv(action_space=spaces.Discrete(2)), max_skip=3)
    env.reset()
    with pytest.raises(ValueError, match=r"Discrete\(2\) must be an integer scalar \(an int, or a 0-d integer array\)"):
        env.step((3, inner_action))


@pytest.mark.parametrize("skip", [np.array([3]), "3", None])
def test_skip_length_that_is_not_a_number_gives_a_clear_value_error(skip):
    env = LazyActWrapper(CountingEnv(), max_skip=3)
    env.reset()
    with pytest.raises(ValueError, match="skip length k"):
        env.step((skip, 0))


def test_tuple_inner_action_of_the_wrong_size_names_the_shape():
    env = LazyActWrapper(CountingEnv(action_space=spaces.MultiDiscrete([2, 3])), max_skip=3)
    env.reset()
    with pytest.raises(ValueError, match=r"must have shape \(2,\), got \[1, 1, 1\] of shape \(3,\)"):
        env.step((0, [1, 1, 1]))


# --- item 3: flat Box actions --------------------------------------------------------------------------------------


def box_env(max_skip: int = 3) -> LazyActWrapper:
    env = LazyActWrapper(CountingEnv(action_space=spaces.Box(-2.0, 2.0, shape=(1,))), max_skip=max_skip)
    env.reset()
    return env


@pytest.mark.parametrize("flat", [np.array([1.0, 100.0]), np.array([1.0, -2.5]), np.array([0.0, np.nan])])
def test_flat_box_action_outside_the_inner_bounds_is_rejected_like_the_tuple_form(flat):
    env = box_env()
    with pytest.raises(ValueError, match=r"not in Box.*low=\[-2\.0\], high=\[2\.0\].*np\.clip"):
        env.step(flat)
    with pytest.raises(ValueError, match=r"not in Box.*low=\[-2\.0\], high=\[2\.0\]"):
        env.step((1, flat[1:]))
    assert env.unwrapped.actions == []


@pytest.mark.parametrize("skip", [-0.4, -1e-3, 3.6, 3.0001, np.inf])
def test_flat_box_skip_coordinate_must_lie_in_the_space_bounds_as_sb3_clips_actions_to_them(skip):
    env = box_env(max_skip=3)
    with pytest.raises(ValueError, match=r"skip coordinate of a flat Box action must be in \[0, 3\]"):
        env.step(np.array([skip, 0.0]))
    assert env.unwrapped.actions == []


@pytest.mark.parametrize("skip, expected_k", [(0.0, 0), (0.4, 0), (0.6, 1), (2.6, 3), (3.0, 3)])
def test_flat_box_skip_coordinate_inside_the_bounds_is_rounded_to_the_nearest_integer(skip, expected_k):
    env = box_env(max_skip=3)
    assert env.decode_action(np.array([skip, 1.5], dtype=np.float32))[0] == expected_k


def test_lazy_ppo_on_a_box_env_still_trains_because_it_clips_its_actions_like_sb3():
    env = make_lazy_vec_env(lambda: CountingEnv(action_space=spaces.Box(-0.1, 0.1, shape=(1,))), n_envs=1, max_skip=2)
    model = LazyPPO("MlpPolicy", env, max_skip=2, n_steps=16, batch_size=16, n_epochs=1, seed=0)
    model.policy.log_std.data.fill_(2.0)  # wide Gaussian: most raw samples leave the bounds and must be clipped
    model.learn(64)
    assert model.num_timesteps >= 64


# --- item 4: evaluation counts only the reported episodes ----------------------------------------------------------


def counting_model() -> LazyPPO:
    env = make_lazy_vec_env(lambda: CountingEnv(terminate_at=EPISODE_LENGTH), n_envs=1, max_skip=4)
    return LazyPPO("MlpPolicy", env, max_skip=4, n_steps=16, batch_size=16, seed=0)


def raw_vec_env(n_envs: int, monitored: bool) -> DummyVecEnv:
    def make() -> Any:
        env = CountingEnv(terminate_at=EPISODE_LENGTH)
        return Monitor(env) if monitored else env

    return DummyVecEnv([make for _ in range(n_envs)])


@pytest.mark.parametrize("monitored", [True, False])
@pytest.mark.parametrize("n_eval_episodes", [1, 4])
def test_vec_env_evaluation_counts_only_the_episodes_it_reports_as_sb3_balances_episode_targets(monitored, n_eval_episodes):
    model = counting_model()
    single = evaluate_lazy_policy(model, raw_vec_env(1, monitored), n_eval_episodes, return_episode_rewards=True)
    several = evaluate_lazy_policy(model, raw_vec_env(3, monitored), n_eval_episodes, return_episode_rewards=True)
    for result in (single, several):
        assert result["episode_lengths"] == [EPISODE_LENGTH] * n_eval_episodes
        assert result["steps"] == sum(result["episode_lengths"])
        assert result["inferences"] == round(result["steps"] * (1 - result["skip_ratio"]))
        assert result["flops"] == result["flops_per_inference"] * result["inferences"]
        assert result["inference_seconds"] > 0
    # the envs are identical and deterministic: every reported episode took the same decisions in both runs
    assert several["inferences"] == single["inferences"]
    assert several["skip_ratio"] == pytest.approx(single["skip_ratio"])
    assert several["flops"] / several["steps"] == pytest.approx(single["flops"] / single["steps"])
    # one env: the counts are those of a plain runner loop over the same episodes (FLOPs per step unchanged)
    runner, env = LazyRunner(model, n_envs=1), raw_vec_env(1, monitored)
    obs, episodes = env.reset(), 0
    while episodes < n_eval_episodes:
        obs, _, dones, _ = env.step(runner.act(obs))
        runner.reset(dones)
        episodes += int(dones[0])
    assert (single["steps"], single["inferences"]) == (runner.steps, runner.inferences)
    assert single["flops"] / single["steps"] == single["flops_per_inference"] * runner.inferences / runner.steps


def test_runner_keeps_per_env_counters():
    model = counting_model()
    runner = LazyRunner(model, n_envs=2)
    env = raw_vec_env(2, monitored=False)
    obs = env.reset()
    for _ in range(7):
        obs, _, dones, _ = env.step(runner.act(obs))
        runner.reset(dones)
    assert runner.env_steps.tolist() == [7, 7]
    assert runner.env_inferences.sum() == runner.inferences
    assert runner.env_inference_seconds.sum() == pytest.approx(runner.inference_seconds)


# --- item 5: NaN observations --------------------------------------------------------------------------------------


class NaNEnv(CountingEnv):
    """CountingEnv whose observations turn NaN from step ``nan_from`` on."""

    def __init__(self, nan_from: int = 0) -> None:
        super().__init__(terminate_at=EPISODE_LENGTH)
        self.nan_from = nan_from

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        obs, info = super().reset(seed=seed)
        return (np.full(1, np.nan, dtype=np.float32) if self.nan_from == 0 else obs), info

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        obs, *rest = super().step(action)
        return (np.full(1, np.nan, dtype=np.float32) if self.t >= self.nan_from else obs), *rest  # type: ignore[return-value]


@pytest.mark.parametrize("algo", ["LazyPPO", "PPO"])
@pytest.mark.parametrize("nan_from", [0, 5])
def test_nan_observations_raise_in_evaluation_as_predict_does(algo, nan_from):
    model = counting_model() if algo == "LazyPPO" else PPO("MlpPolicy", CountingEnv(), n_steps=16, batch_size=16)
    with pytest.raises(ValueError, match=r"observation of env 0 .*contains NaN or inf.*VecCheckNan"):
        evaluate_lazy_policy(model, NaNEnv(nan_from), n_eval_episodes=2, count_flops=False)
    with pytest.raises(ValueError):  # SB3's own path refuses them too
        model.predict(np.full((1, 1), np.nan, dtype=np.float32))


def test_nan_check_names_the_env_of_a_batch():
    runner = LazyRunner(counting_model(), n_envs=3)
    with pytest.raises(ValueError, match=r"env 2 \(of envs \[2\]\)"):
        runner.act(np.array([[0.0], [1.0], [np.inf]], dtype=np.float32))


# --- item 6: per-step ratios against a baseline --------------------------------------------------------------------


def fake_result(steps: int, inferences: int, flops_per_inference: int, seconds: float) -> dict[str, Any]:
    return dict(
        mean_reward=float(steps),
        std_reward=0.0,
        mean_length=float(steps),
        skip_ratio=1 - inferences / steps,
        inferences=inferences,
        steps=steps,
        flops_per_inference=flops_per_inference,
        flops=flops_per_inference * inferences,
        inference_seconds=seconds,
    )


@pytest.fixture
def tiny_model_zips(tmp_path):
    lazy_path, ppo_path = tmp_path / "lazy.zip", tmp_path / "ppo.zip"
    LazyPPO("MlpPolicy", "CartPole-v1", max_skip=4, n_steps=16, batch_size=16).save(lazy_path)
    PPO("MlpPolicy", "CartPole-v1", n_steps=16, batch_size=16).save(ppo_path)
    return lazy_path, ppo_path


def test_eval_with_baseline_prints_per_step_ratios_not_ratios_of_totals(tiny_model_zips, monkeypatch, capsys):
    # the lazy policy fails sooner: 40 steps against 100; per step it costs 0.44 of the PPO, in total 0.176
    lazy = fake_result(steps=40, inferences=16, flops_per_inference=1100, seconds=0.016)
    ppo = fake_result(steps=100, inferences=100, flops_per_inference=1000, seconds=0.05)

    def fake_evaluate(model: Any, env: Any, **kwargs: Any) -> dict[str, Any]:
        return lazy if isinstance(model, LazyPPO) else ppo

    monkeypatch.setattr(evaluation_module, "evaluate_lazy_policy", fake_evaluate)
    lazy_path, ppo_path = tiny_model_zips
    assert main(["eval", str(lazy_path), "--env", "CartPole-v1", "--baseline", str(ppo_path)]) == 0
    output = capsys.readouterr().out
    assert "LazyPPO / PPO per primitive step: FLOPs 0.440, inference time 0.800 (physical limit 1 - SR = 0.400)" in output
    assert "0.176" not in output
    assert per_step_ratio(lazy, ppo, "flops") == pytest.approx(0.44)
    assert np.isnan(per_step_ratio({**lazy, "flops": None}, ppo, "flops"))
    assert np.isnan(per_step_ratio(lazy, {**ppo, "inference_seconds": 0.0}, "inference_seconds"))


# --- item 7: the zoo launcher merges --pretrained-ppo with -params -------------------------------------------------


def parse_hyperparams(argv: list[str]) -> dict[str, Any]:
    # rl-zoo's own parsing of -params (StoreDict: the last occurrence replaces the dict)
    from rl_zoo3.utils import StoreDict

    parser = argparse.ArgumentParser()
    parser.add_argument("--algo")
    parser.add_argument("--env")
    parser.add_argument("-conf", "--conf-file")
    parser.add_argument("-params", "--hyperparams", nargs="+", action=StoreDict, default={})
    return parser.parse_known_args(argv)[0].hyperparams


@pytest.mark.parametrize(
    "user_params, expected",
    [
        (["-params", "n_envs:2", "n_steps:32"], {"n_envs": 2, "n_steps": 32}),
        (["--hyperparams=n_envs:2", "n_steps:32"], {"n_envs": 2, "n_steps": 32}),
        (["-params", "n_envs:1", "-params", "n_envs:2"], {"n_envs": 2}),
        ([], {}),
    ],
)
@pytest.mark.parametrize("before", [True, False])
def test_pretrained_ppo_flag_is_merged_with_the_users_params(tmp_path, user_params, expected, before):
    pytest.importorskip("rl_zoo3")
    from sb3_lazyact.zoo import _with_default_config

    ppo_zip = tmp_path / "ppo.zip"
    ppo_zip.write_bytes(b"")
    flag = ["--pretrained-ppo", str(ppo_zip)]
    base = ["--algo", "lazy_ppo", "--env", "CartPole-v1"]
    argv = [*base, *flag, *user_params] if before else [*base, *user_params, *flag]
    hyperparams = parse_hyperparams(_with_default_config(argv))
    assert hyperparams == {**expected, "pretrained_ppo": str(ppo_zip.resolve())}


def test_users_pretrained_ppo_param_wins_over_the_flag(tmp_path):
    pytest.importorskip("rl_zoo3")
    from sb3_lazyact.zoo import _with_default_config

    (tmp_path / "a.zip").write_bytes(b"")
    argv = ["--algo", "lazy_ppo", "--pretrained-ppo", str(tmp_path / "a.zip"), "-params", "pretrained_ppo:'b.zip'"]
    assert parse_hyperparams(_with_default_config(argv)) == {"pretrained_ppo": "b.zip"}


def test_zoo_train_from_a_pretrained_ppo_keeps_the_users_params(tmp_path):
    pytest.importorskip("rl_zoo3")
    ppo_zip = tmp_path / "ppo.zip"
    PPO("MlpPolicy", "CartPole-v1", n_steps=16, batch_size=16).save(ppo_zip)
    command = [sys.executable, "-m", "sb3_lazyact.zoo", "train", "--algo", "lazy_ppo", "--env", "CartPole-v1"]
    flags = ["-f", str(tmp_path), "-n", "64", "--seed", "0", "--num-threads", "1", "--eval-freq", "-1"]
    params = ["-params", "n_envs:2", "n_steps:16", "batch_size:16"]
    result = subprocess.run(
        [*command, *flags, *params, "--pretrained-ppo", str(ppo_zip)], capture_output=True, text=True, timeout=600
    )
    assert result.returncode == 0, result.stderr[-3000:]
    run = tmp_path / "lazy_ppo" / "CartPole-v1_1"
    model = LazyPPO.load(run / "CartPole-v1.zip")
    assert model.n_envs == 2 and model.n_steps == 16 and model.trainable == "all"
    args = yaml.unsafe_load((run / "CartPole-v1" / "args.yml").read_text())
    assert dict(args["hyperparams"]) == {
        "n_envs": 2,
        "n_steps": 16,
        "batch_size": 16,
        "pretrained_ppo": str(ppo_zip.resolve()),
    }
    config = dict(yaml.unsafe_load((run / "CartPole-v1" / "config.yml").read_text()))
    assert config["n_envs"] == 2 and config["pretrained_ppo"] == str(ppo_zip.resolve())


# --- item 8: the command line checks its arguments before any work ------------------------------------------------


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--episodes", "0"], "argument --episodes: must be an int >= 1, got '0'"),
        (["--pretrain-timesteps", "0"], "argument --pretrain-timesteps: must be an int >= 1, got '0'"),
        (["--finetune-timesteps", "-5"], "argument --finetune-timesteps: must be an int >= 1, got '-5'"),
        (["--seed", "-1"], "argument --seed: must be an int >= 0, got '-1'"),
        (["--target-skip-ratio", "0.95"], "argument --target-skip-ratio: target_skip_ratio must be a float in [0"),
        (["--target-skip-ratio", "nan"], "argument --target-skip-ratio: must be a finite float, got 'nan'"),
        (["--threads", "0"], "argument --threads: must be an int >= 1, got '0'"),
    ],
)
def test_demo_checks_its_arguments_before_training(flags, message, monkeypatch, capsys):
    import sb3_lazyact.quickstart

    def no_training(**kwargs: Any) -> None:
        raise AssertionError("the demo started training")

    monkeypatch.setattr(sb3_lazyact.quickstart, "run_demo", no_training)
    with pytest.raises(SystemExit) as exit_info:
        main(["demo", *flags])
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize("command", ["eval", "grid"])
def test_eval_and_grid_refuse_a_negative_seed(command, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main([command, str(tmp_path / "model.zip"), "--env", "CartPole-v1", "--seed", "-3"])
    assert exit_info.value.code == 2
    assert "argument --seed: must be an int >= 0, got '-3'" in capsys.readouterr().err


@pytest.mark.parametrize(
    "error",
    [
        ValueError("{path} is damaged or not an SB3 model zip (BadZipFile: Bad CRC-32);\nsave the model again"),
        FileNotFoundError("[Errno 2] No such file or directory: 'policy.pth'"),
    ],
)
@pytest.mark.parametrize("which", ["MODEL", "--baseline"])
def test_eval_turns_a_load_error_into_one_line_naming_the_path(error, which, tmp_path, monkeypatch, capsys):
    model_path, baseline_path = tmp_path / "lazy.zip", tmp_path / "ppo.zip"
    LazyPPO("MlpPolicy", "CartPole-v1", max_skip=2, n_steps=16, batch_size=16).save(model_path)
    PPO("MlpPolicy", "CartPole-v1", n_steps=16, batch_size=16).save(baseline_path)
    damaged = model_path if which == "MODEL" else baseline_path
    cls = LazyPPO if which == "MODEL" else PPO

    def failing_load(path: Any, *args: Any, **kwargs: Any) -> None:
        raise type(error)(str(error).replace("{path}", str(path)))

    monkeypatch.setattr(cls, "load", failing_load)
    argv = ["eval", str(model_path), "--env", "CartPole-v1", "--episodes", "1", "--baseline", str(baseline_path)]
    assert main(argv) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ")
    assert str(damaged) in lines[0] and "Traceback" not in captured.err
    if which == "--baseline":
        assert lines[0].startswith("error: --baseline")


def damage(path: Any, how: str) -> None:
    content = path.read_bytes()
    if how == "truncated":
        path.write_bytes(content[: len(content) // 2])
        return
    with zipfile.ZipFile(io.BytesIO(content)) as source, zipfile.ZipFile(path, "w") as target:
        for item in source.infolist():
            data = source.read(item.filename)
            target.writestr(item, data[:50] if item.filename == "policy.pth" else data)


@pytest.mark.parametrize("how", ["truncated", "policy_pth_cut"])
@pytest.mark.parametrize("which", ["MODEL", "--baseline"])
def test_eval_reports_a_really_damaged_zip_in_one_line(how, which, tmp_path, capsys):
    model_path, baseline_path = tmp_path / "lazy.zip", tmp_path / "ppo.zip"
    LazyPPO("MlpPolicy", "CartPole-v1", max_skip=2, n_steps=16, batch_size=16).save(model_path)
    PPO("MlpPolicy", "CartPole-v1", n_steps=16, batch_size=16).save(baseline_path)
    damaged = model_path if which == "MODEL" else baseline_path
    damage(damaged, how)
    argv = ["eval", str(model_path), "--env", "CartPole-v1", "--episodes", "1", "--baseline", str(baseline_path)]
    assert main(argv) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and str(damaged) in lines[0], captured.err
