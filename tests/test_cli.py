import re

import pytest
from stable_baselines3 import PPO
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_lazyact import LazyPPO, evaluate_lazy_policy
from sb3_lazyact.__main__ import main

ENV_ID = "CartPole-v1"


@pytest.fixture(scope="module")
def saved_models(tmp_path_factory):
    folder = tmp_path_factory.mktemp("models")
    # SB3's orthogonal skip init: a model that skips from the start (the default starts without skipping at eps 0)
    lazy = LazyPPO(
        "MlpPolicy", ENV_ID, max_skip=4, n_steps=32, batch_size=32, seed=0, policy_kwargs=dict(initial_no_skip_prob=None)
    ).learn(300)
    ppo = PPO("MlpPolicy", ENV_ID, n_steps=64, batch_size=64, seed=0).learn(300)
    lazy.save(folder / "lazy.zip")
    ppo.save(folder / "ppo.zip")
    return folder / "lazy.zip", folder / "ppo.zip"


def table_rows(output: str) -> dict[str, list[str]]:
    rows = {}
    for line in output.splitlines():
        cells = [cell.strip() for cell in line.strip().strip("|").split("|")]
        if line.startswith("| ") and cells[0] != "model":
            rows[cells[0]] = cells
    return rows


def seeded_env(seed: int) -> DummyVecEnv:
    import gymnasium as gym

    env = DummyVecEnv([lambda: Monitor(gym.make(ENV_ID))])
    env.seed(seed)
    return env


def test_eval_prints_the_table(saved_models, capsys):
    lazy_path, _ = saved_models
    assert main(["eval", str(lazy_path), "--env", ENV_ID, "--episodes", "3", "--seed", "7"]) == 0
    output = capsys.readouterr().out
    header = "| model | return (mean +- std) | mean length | skip ratio | inferences | steps | FLOPs / inference | total FLOPs"
    assert header in output
    rows = table_rows(output)
    assert list(rows) == ["LazyPPO"]
    # the same numbers as evaluate_lazy_policy on an env with the same seed
    expected = evaluate_lazy_policy(LazyPPO.load(lazy_path), seeded_env(7), n_eval_episodes=3)
    row = rows["LazyPPO"]
    assert row[1] == f"{expected['mean_reward']:.2f} +- {expected['std_reward']:.2f}"
    assert row[3] == f"{expected['skip_ratio']:.3f}"
    assert int(row[4]) == expected["inferences"] < int(row[5]) == expected["steps"]
    assert int(row[6].replace(",", "")) == expected["flops_per_inference"]
    assert float(row[7]) == pytest.approx(expected["flops"], rel=1e-3)
    assert float(row[8]) > 0
    assert "LazyPPO / PPO" not in output


def test_eval_with_baseline_and_quantize(saved_models, capsys):
    lazy_path, ppo_path = saved_models
    argv = ["eval", str(lazy_path), "--env", ENV_ID, "--episodes", "2", "--baseline", str(ppo_path), "--quantize"]
    assert main([*argv, "--threads", "1"]) == 0
    output = capsys.readouterr().out
    rows = table_rows(output)
    assert list(rows) == ["LazyPPO (int8)", "PPO (int8)"]
    assert rows["PPO (int8)"][3] == "0.000" and rows["PPO (int8)"][4] == rows["PPO (int8)"][5]
    pattern = (
        r"LazyPPO / PPO per primitive step: FLOPs ([0-9.]+), inference time ([0-9.]+) "
        r"\(physical limit 1 - SR = ([0-9.]+)\)"
    )
    match = re.search(pattern, output)
    assert match is not None, output
    # per primitive step: total FLOPs over steps of each model
    lazy_flops, ppo_flops = float(rows["LazyPPO (int8)"][7]), float(rows["PPO (int8)"][7])
    lazy_steps, ppo_steps = int(rows["LazyPPO (int8)"][5]), int(rows["PPO (int8)"][5])
    assert float(match.group(1)) == pytest.approx((lazy_flops / lazy_steps) / (ppo_flops / ppo_steps), abs=2e-3)
    assert float(match.group(3)) == pytest.approx(1 - float(rows["LazyPPO (int8)"][3]), abs=2e-3)
    assert "FLOPs are those of the float model" in output


def test_eval_rejects_a_plain_ppo_zip(saved_models, capsys):
    _, ppo_path = saved_models
    assert main(["eval", str(ppo_path), "--env", ENV_ID]) == 2
    captured = capsys.readouterr()
    assert f"error: {ppo_path} is not a LazyPPO model" in captured.err
    assert "LazyPPO.from_ppo" in captured.err and "Traceback" not in captured.err + captured.out


def test_eval_errors(saved_models, tmp_path, capsys):
    lazy_path, _ = saved_models
    missing = tmp_path / "missing.zip"
    assert main(["eval", str(missing), "--env", ENV_ID]) == 2
    assert f"error: MODEL {missing} does not exist" in capsys.readouterr().err
    assert main(["eval", str(lazy_path), "--env", ENV_ID, "--baseline", str(missing)]) == 2
    assert f"error: --baseline {missing} does not exist" in capsys.readouterr().err
    assert main(["eval", str(lazy_path), "--env", ENV_ID, "--baseline", str(lazy_path)]) == 2
    assert "--baseline must be a plain PPO model" in capsys.readouterr().err
    not_a_zip = tmp_path / "notes.txt"
    not_a_zip.write_text("not a model")
    assert main(["eval", str(not_a_zip), "--env", ENV_ID]) == 2
    assert "wasn't a zip-file" in capsys.readouterr().err
    assert main(["eval", str(lazy_path), "--env", ENV_ID, "--baseline", str(not_a_zip)]) == 2
    captured = capsys.readouterr()
    assert "error: --baseline:" in captured.err and "wasn't a zip-file" in captured.err and "Traceback" not in captured.err
    assert main(["eval", str(lazy_path), "--env", "NoSuchEnv-v0"]) == 2
    assert "error: --env 'NoSuchEnv-v0' cannot be made" in capsys.readouterr().err
    assert main(["eval", str(lazy_path), "--env", "MountainCar-v0"]) == 2
    assert "error: observation_space mismatch" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:
        main(["eval", str(lazy_path), "--env", ENV_ID, "--episodes", "0"])
    assert exit_info.value.code == 2
    assert "--episodes: must be an int >= 1, got '0'" in capsys.readouterr().err


def test_demo_still_runs(capsys):
    argv = ["demo", "--pretrain-timesteps", "256", "--finetune-timesteps", "256", "--episodes", "1"]
    assert main(argv) == 0
    output = capsys.readouterr().out
    assert "CartPole-v1, deterministic evaluation over 1 episodes" in output
    assert "LazyPPO  return" in output
