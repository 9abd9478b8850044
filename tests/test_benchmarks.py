"""The benchmark helpers that decide what a result says: the reproducibility check of two suite runs."""

import json

import numpy as np
import pytest

from benchmarks.compare_runs import compare, mappo_benchmark_settings


def suite_json(scores: list[float], skip_ratios: list[float], spread_returns: list[float]) -> dict:
    """:return: A minimal suite JSON: one single-agent cell and one multi-agent cell, one row per seed"""

    def row(model: str, seed: int, score: float, ratio: float, seconds: float) -> dict:
        measured = dict(mean_reward=score, skip_ratio=ratio, inference_seconds=seconds, steps=100)
        return dict(task="CartPole-v1", model=model, seed=seed, **measured)

    single = [
        dict(
            task="CartPole-v1",
            seed=seed,
            # the lazy model's network time per step is (1 - skip ratio) of PPO's
            rows=[row("PPO (P+F)", seed, 500.0, 0.0, 1.0), row("LazyPPO 0.8", seed, score, ratio, 1.0 - ratio)],
            throughput={"LazyPPO 0.8": 2.0},
        )
        for seed, (score, ratio) in enumerate(zip(scores, skip_ratios, strict=True))
    ]
    multi_rows = [
        dict(model="LazyMAPPO fine-tuned", target=0.4, seed=seed, det_return=value, det_skip_ratio=0.5)
        for seed, value in enumerate(spread_returns)
    ]
    return dict(single_agent=single, multi_agent=[dict(agents=3, rows=multi_rows)])


def by_cell(records: list[dict]) -> dict[tuple[str, str, str], dict]:
    return {(r["setting"], r["model"], r["metric"]): r for r in records}


def test_identical_runs_are_within_noise_seed_for_seed():
    raw = suite_json([400.0, 450.0, 500.0], [0.7, 0.75, 0.8], [-60.0, -58.0, -57.0])
    records = compare(raw, raw)
    # single-agent: score and skip ratio of both models, the lazy model's time ratio and throughput; multi: 2
    assert len(records) == 8
    assert all(r["within_noise"] and r["max_seed_difference"] == 0.0 for r in records)


def test_difference_against_twice_the_standard_error():
    first = suite_json([400.0, 450.0, 500.0], [0.7, 0.75, 0.8], [-60.0, -58.0, -56.0])
    # scores: std 50 in both runs, standard error sqrt(2 * 50^2 / 3) = 40.8; a shift of 60 is within 2 x 40.8
    # skip ratios: std 0.05, standard error 0.0408; a shift of 0.1 is more than 2 x 0.0408
    second = suite_json([460.0, 510.0, 560.0], [0.8, 0.85, 0.9], [-60.0, -58.0, -56.0])
    cells = by_cell(compare(first, second))
    score = cells[("CartPole-v1", "LazyPPO 0.8", "score")]
    assert score["difference"] == pytest.approx(60.0)
    assert score["standard_error"] == pytest.approx((2 * 50.0**2 / 3) ** 0.5)
    assert score["within_noise"]
    assert score["max_seed_difference"] == pytest.approx(60.0)
    ratio = cells[("CartPole-v1", "LazyPPO 0.8", "skip ratio")]
    assert not ratio["within_noise"]
    time_ratio = cells[("CartPole-v1", "LazyPPO 0.8", "time ratio")]
    assert time_ratio["mean_a"] == pytest.approx(0.25) and time_ratio["mean_b"] == pytest.approx(0.15)
    spread = cells[("simple_spread N=3", "LazyMAPPO fine-tuned 0.4", "score")]
    assert spread["within_noise"] and spread["max_seed_difference"] == 0.0


def test_a_change_where_seeds_agree_is_outside_noise():
    # every seed agrees within each run: any change of the mean has no seed noise to hide in
    first = suite_json([500.0, 500.0, 500.0], [0.0, 0.0, 0.0], [-60.0])
    second = suite_json([499.0, 499.0, 499.0], [0.0, 0.0, 0.0], [-60.0])
    cells = by_cell(compare(first, second))
    assert not cells[("CartPole-v1", "LazyPPO 0.8", "score")]["within_noise"]
    assert cells[("CartPole-v1", "LazyPPO 0.8", "skip ratio")]["within_noise"]


def mappo_json(command: str, returns: list[float]) -> dict:
    """:return: A minimal ``benchmarks.mappo_benchmark`` JSON: a MAPPO row and a fine-tuned row per seed"""
    rows = []
    for seed, value in enumerate(returns):
        rows.append(dict(model="MAPPO", target=0.0, seed=seed, det_return=-55.0 - seed, det_skip_ratio=0.0))
        rows.append(dict(model="LazyMAPPO fine-tuned", target=0.4, seed=seed, det_return=value, det_skip_ratio=0.42))
    return dict(command=command, rows=rows)


def test_mappo_benchmark_results_compare_as_one_group_named_by_their_command():
    command = "python -m benchmarks.mappo_benchmark --agents 5 --seeds 0 1 --timesteps 250000 --jobs 2 --name x"
    assert mappo_benchmark_settings(mappo_json(command, [])) == (5, 250_000)
    # the defaults of the parser apply where the command does not say
    assert mappo_benchmark_settings(mappo_json("python -m benchmarks.mappo_benchmark --jobs 3", [])) == (3, 400_000)
    first = mappo_json(command, [-60.0, -58.0])
    second = mappo_json(command, [-60.0, -48.0])
    cells = by_cell(compare(first, second))
    assert set(cells) == {
        ("simple_spread N=5", model, metric)
        for model in ("MAPPO", "LazyMAPPO fine-tuned 0.4")
        for metric in ("score", "skip ratio")
    }
    fine_tuned = cells[("simple_spread N=5", "LazyMAPPO fine-tuned 0.4", "score")]
    assert fine_tuned["difference"] == pytest.approx(5.0)
    assert fine_tuned["max_seed_difference"] == pytest.approx(10.0)
    assert cells[("simple_spread N=5", "MAPPO", "score")]["max_seed_difference"] == 0.0


def test_a_scratch_only_run_takes_the_mappo_rows_of_its_seeds_from_an_earlier_run_of_the_same_settings(tmp_path):
    from benchmarks.mappo_benchmark import build_parser, earlier_mappo_rows

    command = "python -m benchmarks.mappo_benchmark --agents 3 --seeds 0 1 2 --timesteps 400000 --jobs 2 --no-scratch"
    raw = mappo_json(command, [-56.0, -57.0, -58.0])
    raw["curves"] = {"MAPPO 0.0": [[dict(timesteps=1, seed=seed)] for seed in (0, 1, 2)]}
    path = tmp_path / "earlier.json"
    path.write_text(json.dumps(raw))
    args = build_parser().parse_args(["--seeds", "2", "0", "--scratch-only", "--mappo-rows", str(path)])
    rows, curves = earlier_mappo_rows([path], args)
    assert [(row["model"], row["seed"], row["det_return"]) for row in rows] == [("MAPPO", 2, -57.0), ("MAPPO", 0, -55.0)]
    assert [curve[0]["seed"] for curve in curves] == [2, 0]
    with pytest.raises(ValueError, match="its --agents is 3, here 5"):
        earlier_mappo_rows([path], build_parser().parse_args(["--agents", "5", "--seeds", "0"]))
    with pytest.raises(ValueError, match="its --timesteps is 400000, here 1000"):
        earlier_mappo_rows([path], build_parser().parse_args(["--timesteps", "1000", "--seeds", "0"]))
    with pytest.raises(ValueError, match="its --det-episodes is 100, here 1000"):
        earlier_mappo_rows([path], build_parser().parse_args(["--det-episodes", "1000", "--seeds", "0"]))
    with pytest.raises(ValueError, match=r"no MAPPO row for seeds \[3\] \(they hold \[0, 1, 2\]\)"):
        earlier_mappo_rows([path], build_parser().parse_args(["--seeds", "0", "3"]))


def test_mappo_rows_from_several_earlier_runs_merge_by_seed_and_a_retrained_half_must_retrace_their_curves(tmp_path):
    from benchmarks.mappo_benchmark import build_parser, check_mappo_prefix, earlier_mappo_rows

    paths = []
    for seeds in ((0, 1), (2, 3)):
        command = f"python -m benchmarks.mappo_benchmark --agents 5 --seeds {seeds[0]} {seeds[1]} --timesteps 250000"
        raw = mappo_json(command, [-60.0, -61.0])
        for row in raw["rows"]:
            row["seed"] += seeds[0]
            if row["model"] == "MAPPO":
                row["det_return"] = -100.0 - row["seed"]
        raw["curves"] = {"MAPPO 0.0": [[dict(timesteps=40000, r=seed), dict(timesteps=80000, r=-seed)] for seed in seeds]}
        paths.append(tmp_path / f"earlier{seeds[0]}.json")
        paths[-1].write_text(json.dumps(raw))
    args = build_parser().parse_args(["--agents", "5", "--timesteps", "250000", "--seeds", "3", "0"])
    rows, curves = earlier_mappo_rows(paths, args)
    assert [(row["seed"], row["det_return"]) for row in rows] == [(3, -103.0), (0, -100.0)]
    check_mappo_prefix([3, 0], [[dict(timesteps=40000, r=3)], [dict(timesteps=40000, r=0)]], curves)
    with pytest.raises(ValueError, match="seed 0: the MAPPO trained here to B/2 differs"):
        check_mappo_prefix([3, 0], [[dict(timesteps=40000, r=3)], [dict(timesteps=40000, r=0.5)]], curves)
    # a seed in two files must have the same MAPPO row in both
    clash = json.loads(paths[1].read_text())
    clash["rows"][0]["seed"] = 0
    paths[1].write_text(json.dumps(clash))
    with pytest.raises(ValueError, match="two files hold different MAPPO rows of seed 0"):
        earlier_mappo_rows(paths, args)


def test_fixed_repeat_holds_the_action_and_counts_primitive_steps():
    import gymnasium as gym

    from benchmarks.frontier import FixedRepeat

    env = FixedRepeat(gym.make("CartPole-v1"), repeat=3)
    env.reset(seed=0)
    _, reward, terminated, truncated, info = env.step(0)
    assert (reward, info["primitive_steps"]) == (3.0, 3)
    # pushing one way ends the episode; the last repeat stops there and says how many steps ran
    steps = [info["primitive_steps"]]
    while not (terminated or truncated):
        _, reward, terminated, truncated, info = env.step(0)
        steps.append(info["primitive_steps"])
    assert all(n == 3 for n in steps[:-1]) and 1 <= steps[-1] <= 3
    assert reward == steps[-1]


def frontier_cell(kind: str, parameter: float, seed: int, score: float, ratio: float) -> dict:
    key = "eps" if kind == "lazy" else "repeat"
    return {"kind": kind, key: parameter, "seed": seed, "score": score, "skip_ratio": ratio, "in_band": True}


def test_frontier_verdict_compares_at_the_fixed_repeats_skip_ratios():
    from benchmarks.frontier import interpolate, summarise

    assert interpolate([(0.5, 1.0), (0.8, 0.4)], 0.7) == pytest.approx(0.6)
    assert interpolate([(0.5, 1.0), (0.8, 0.4)], 0.9) is None
    scores = {0: (100.0, 0.0), 1: (100.0, 0.0)}
    lazy = [frontier_cell("lazy", eps, seed, score, eps) for seed in (0, 1) for eps, score in ((0.5, 100.0), (0.8, 40.0))]
    # a fixed repeat 3 (0.667) at 80: LazyPPO's frontier there is 100 - 60 * (0.167 / 0.3) = 66.7, below it
    above = summarise("T", lazy + [frontier_cell("repeat", 3, s, 80.0, 2 / 3) for s in (0, 1)], scores)
    assert above["at_or_above"] is False
    assert above["comparisons"][0]["lazy_score"] == pytest.approx(1.0 - 0.6 * (2 / 3 - 0.5) / 0.3)
    below = summarise("T", lazy + [frontier_cell("repeat", 3, s, 50.0, 2 / 3) for s in (0, 1)], scores)
    assert below["at_or_above"] is True
    # a repeat outside LazyPPO's range of skip ratios is not compared
    outside = summarise("T", lazy + [frontier_cell("repeat", 7, s, 10.0, 6 / 7) for s in (0, 1)], scores)
    assert outside["at_or_above"] is None


def test_frontier_gives_each_fixed_repeat_baseline_its_own_verdict():
    from benchmarks.frontier import markdown, summarise

    scores = {0: (100.0, 0.0), 1: (100.0, 0.0)}
    lazy = [frontier_cell("lazy", eps, seed, score, eps) for seed in (0, 1) for eps, score in ((0.5, 100.0), (0.8, 40.0))]
    # the per-decision repeat 3 is under LazyPPO's frontier, the one with LazyPPO's rollout above it
    repeats = [frontier_cell("repeat", 3, s, 50.0, 2 / 3) for s in (0, 1)]
    converted = [frontier_cell("repeat_converted", 3, s, 80.0, 2 / 3) for s in (0, 1)]
    for cell in lazy + repeats + converted:
        cell.update(train_seconds=1.0, commit="abc")
    summary = summarise("T", lazy + repeats + converted, scores)
    assert (summary["at_or_above"], summary["at_or_above_converted"]) == (True, False)
    assert summarise("T", lazy + repeats, scores)["at_or_above_converted"] is None
    text = markdown({**summary, "task": "CartPole-v1"}, lazy + repeats + converted, scores)
    assert "**Verdict against the fixed repeat:** LazyPPO's frontier is at or above that of the fixed repeat" in text
    assert "**Verdict against the fixed repeat with LazyPPO's rollout:** LazyPPO's frontier is below that of" in text
    assert "| PPO repeat 3, LazyPPO's rollout | 0 | 80.0 |" in text


def test_converted_repeat_gets_lazy_ppos_rollout_at_the_same_skip_ratio():
    from types import SimpleNamespace

    from benchmarks.frontier import FINETUNE_PPO_SETTINGS, repeat_settings

    ppo = SimpleNamespace(n_steps=128, batch_size=256, gamma=0.99)
    # repeat 5 is skip ratio 0.8: LazyPPO's from_ppo takes round(128 * 0.2) = 26 decisions and a mini-batch of 51
    assert repeat_settings("Acrobot-v1", ppo, 5, 8, converted=True) == {"gamma": 0.99**5, "n_steps": 26, "batch_size": 51}
    assert repeat_settings("Acrobot-v1", ppo, 5, 8, converted=False) == {"gamma": 0.99**5}
    # a rollout too small for the mini-batch caps it, as from_ppo does (8 x 2 decisions)
    assert repeat_settings("Acrobot-v1", SimpleNamespace(n_steps=8, batch_size=64, gamma=0.9), 5, 8, True)["batch_size"] == 13
    assert repeat_settings("Acrobot-v1", SimpleNamespace(n_steps=8, batch_size=64, gamma=0.9), 5, 1, True)["batch_size"] == 2
    # settings the task gives explicitly (CartPole's, in decisions) are LazyPPO's too: kept as they are
    explicit = repeat_settings("CartPole-v1", ppo, 5, 8, converted=True)
    assert (explicit["n_steps"], explicit["batch_size"]) == (
        FINETUNE_PPO_SETTINGS["CartPole-v1"]["n_steps"],
        FINETUNE_PPO_SETTINGS["CartPole-v1"]["batch_size"],
    )


def test_pistonball_benchmark_trains_both_models_and_counts_agent_steps():
    pytest.importorskip("pymunk", reason="pistonball needs pettingzoo[butterfly]")
    import numpy as np

    from benchmarks import pistonball

    env_fn = pistonball.PistonballFactory(n_pistons=3, max_cycles=8, size=36, frame_stack=2)
    env = env_fn()
    observations, _ = env.reset(seed=0)
    assert observations["piston_0"].shape == (36, 36, 2)
    state = env.state()
    assert state.shape == (*pistonball.STATE_SHAPE, 1) and state.dtype == np.uint8 and state.max() > 0
    with pytest.raises(ValueError, match=r"size=32 .*36"):
        pistonball.PistonballFactory(size=32)
    tiny = dict(n_envs=1, n_steps=8, batch_size=12, n_epochs=1)
    mappo, mappo_curve, _ = pistonball.train_mappo(env_fn, 16, 8, seed=0, **tiny)
    # every MAPPO decision is one agent-step: two rollouts of 8 steps x 3 pistons, one inference each
    assert [point["agent_steps"] for point in mappo_curve] == [24, 48]
    assert all(point["inferences_per_agent_step"] == 1.0 and point["skip_ratio"] == 0.0 for point in mappo_curve)
    assert mappo.num_decisions == 48 and mappo_curve[-1]["agent_steps_per_second"] > 0
    lazy, lazy_curve, _ = pistonball.train_lazy_mappo(env_fn, 16, 8, seed=0, **tiny)
    # n_steps converted to decisions at eps 0.4 (round(8 * 0.6) = 5); the skip head starts at the target
    assert lazy.n_steps == 5 and lazy.target_skip_ratio == 0.4
    point = lazy_curve[-1]
    assert 0.0 < point["skip_ratio"] < 1.0 and point["inferences_per_agent_step"] == pytest.approx(1.0 - point["skip_ratio"])
    evaluation = pistonball.evaluate(lazy, env_fn, n_episodes=1, seed=0)
    assert 0.0 < evaluation["det_inferences_per_agent_step"] <= 1.0
    random = pistonball.random_policy(env_fn, n_episodes=2, seed=0)
    assert random["agent_steps_per_second"] > 0 and np.isfinite(random["mean_return"])
    for model in (mappo, lazy):
        model.env.close()


def test_minatar_breakout_baseline_ships_with_its_settings_and_time_limit():
    """rl-zoo has no MinAtar entry: the shipped baseline uses the suite's settings and the 10,000-step time limit."""
    from benchmarks.baselines import BUDGETS, load_baseline, zoo_hyperparameters
    from benchmarks.common import MINATAR_MAX_EPISODE_STEPS, env_source
    from benchmarks.constraint_defaults import eval_env
    from sb3_lazyact import MinAtarCNN, evaluate_lazy_policy

    task = "MinAtar/Breakout-v1"
    assert env_source("CartPole-v1") == "CartPole-v1"
    env = env_source(task)()
    assert env.spec.max_episode_steps == MINATAR_MAX_EPISODE_STEPS
    env.close()
    assert zoo_hyperparameters(task)["policy_kwargs"]["features_extractor_class"] is MinAtarCNN
    ppo, record = load_baseline(task)
    assert record["budget"] == BUDGETS[task]
    assert isinstance(ppo.policy.features_extractor, MinAtarCNN)
    # a policy that has learned: the record's score is far above random, and so is a fresh evaluation of the zip
    assert record["score_mean"] > 10 * record["random_score"]
    result = evaluate_lazy_policy(ppo, eval_env(task, 0), n_eval_episodes=3, count_flops=False)
    assert result["mean_reward"] > 5 * record["random_score"]


def test_pendulum_baseline_ships_with_gsde_and_converts():
    """rl-zoo's Pendulum PPO uses gSDE: the baseline keeps it, and from_ppo carries it over."""
    from benchmarks.baselines import load_baseline, zoo_hyperparameters
    from benchmarks.constraint_defaults import eval_env
    from sb3_lazyact import LazyPPO, evaluate_lazy_policy, make_lazy_vec_env

    task = "Pendulum-v1"
    assert zoo_hyperparameters(task)["use_sde"] and zoo_hyperparameters(task)["sde_sample_freq"] == 4
    ppo, record = load_baseline(task)
    assert ppo.use_sde and record["score_mean"] > -250 and record["random_score"] < -1000
    lazy = LazyPPO.from_ppo(ppo, make_lazy_vec_env(task, max_skip=9, gamma=ppo.gamma), max_skip=9, target_skip_ratio=0.0)
    assert lazy.use_sde and lazy.sde_sample_freq == 4
    # at target 0 the converted policy acts as the PPO (P(k = 0) = 0.99 start: nearly every state is a decision)
    result = evaluate_lazy_policy(lazy, eval_env(task, 0), n_eval_episodes=2, count_flops=False)
    assert result["skip_ratio"] < 0.05 and result["mean_reward"] > -400


def test_mountaincar_baseline_reads_rl_zoos_policy_kwargs_and_converts_at_the_target():
    """rl-zoo's MountainCarContinuous PPO: gSDE, observation normalisation and policy_kwargs written as an expression."""
    from benchmarks.baselines import load_baseline, ppo_arguments, zoo_hyperparameters
    from benchmarks.constraint_defaults import eval_env
    from sb3_lazyact import LazyPPO, evaluate_lazy_policy, make_lazy_vec_env

    task = "MountainCarContinuous-v0"
    arguments = ppo_arguments(zoo_hyperparameters(task))
    assert arguments["use_sde"] and arguments["policy_kwargs"] == {"log_std_init": -3.29, "ortho_init": False}
    ppo, record = load_baseline(task)
    assert ppo.use_sde and ppo.get_vec_normalize_env() is not None
    assert record["score_mean"] > 50 and record["random_score"] < 0
    lazy = LazyPPO.from_ppo(ppo, make_lazy_vec_env(task, max_skip=9, gamma=ppo.gamma), max_skip=9, target_skip_ratio=0.5)
    # the converted policy reaches the goal from the start (holding its push costs little here)
    result = evaluate_lazy_policy(lazy, eval_env(task, 0), n_eval_episodes=1, count_flops=False)
    assert result["mean_reward"] > 50 and abs(result["skip_ratio"] - 0.5) < 0.05


def test_frontier_tables_every_deploy_rule_of_the_same_models():
    from benchmarks.frontier import rules_table

    def cell(seed: int, mean_score: float, mode_score: float) -> dict:
        deployed = {
            "mode": {"score": mode_score, "skip_ratio": 0.50, "in_band": True},
            "mean": {"score": mean_score, "skip_ratio": 0.52, "in_band": True},
            "sample": {"score": 50.0, "skip_ratio": 0.40, "in_band": False},
        }
        sampled = {"score": 20.0, "skip_ratio": 0.5, "in_band": True}
        return {"kind": "lazy", "eps": 0.5, "seed": seed, "default_rule": "mean", "rules": deployed, "sampled": sampled}

    scores = {0: (100.0, 0.0), 1: (100.0, 0.0)}
    lines = rules_table([cell(0, 60.0, 100.0), cell(1, 80.0, 90.0), {"kind": "repeat", "seed": 0}], scores)
    row = [line for line in lines if line.startswith("| 0.5 |")]
    assert row == ["| 0.5 | 2 | 0.95 / 0.500, 2/2 | 0.70 / 0.520, 2/2 | 0.50 / 0.400, 0/2 | 0.20 / 0.500, 2/2 |"]
    assert "default: `mean`" in "\n".join(lines)
    # cells from before the rules were recorded give no table
    assert rules_table([{"kind": "lazy", "eps": 0.5, "seed": 0}], scores) == []


def test_pooled_mappo_runs_pair_each_lazy_seed_with_its_mappo_and_refuse_mismatched_runs():
    from benchmarks.pool_mappo_runs import paired_differences, pool_rows

    command = "python -m benchmarks.mappo_benchmark --agents 3 --seeds {} --targets 0.4 --timesteps 400000 --no-scratch"
    first = mappo_json(command.format("0 1"), [-56.0, -60.0])  # MAPPO -55, -56: differences -1, -4
    second = mappo_json(command.format("0 1 2"), [-56.0, -60.0, -57.0])
    # the seeds 0 and 1 of the second run repeat the first's rows: they are kept once; its seed 2 (MAPPO -57) adds 0
    rows, settings = pool_rows({"first": first, "second": second})
    assert settings["agents"] == 3 and settings["det_episodes"] == 100
    assert [(row["model"], row["seed"]) for row in rows] == [("MAPPO", 0), ("MAPPO", 1), ("MAPPO", 2)] + [
        ("LazyMAPPO fine-tuned", seed) for seed in (0, 1, 2)
    ]
    (record,) = paired_differences(rows)
    assert record["seeds"] == [0, 1, 2] and record["mappo_mean_return"] == pytest.approx(-56.0)
    assert record["mean_difference"] == pytest.approx(-5.0 / 3)
    assert record["difference_std"] == pytest.approx(np.std([-1.0, -4.0, 0.0], ddof=1))
    assert record["standard_error"] == pytest.approx(record["difference_std"] / np.sqrt(3))
    assert record["relative"] == pytest.approx((-5.0 / 3) / 56.0) and record["in_band"]
    # a skip ratio out of [eps - 0.03, eps + 0.10] on one seed fails the band
    rows[-1] = {**rows[-1], "det_skip_ratio": 0.36}
    assert not paired_differences(rows)[0]["in_band"]
    # the same seed with another return, another budget, a lazy seed without its MAPPO: refused
    changed = mappo_json(command.format("0"), [-50.0])
    with pytest.raises(ValueError, match=r"different LazyMAPPO fine-tuned rows for target 0\.4, seed 0"):
        pool_rows({"first": first, "changed": changed})
    other_budget = mappo_json(command.format("5").replace("400000", "250000"), [-50.0])
    with pytest.raises(ValueError, match="other: its --timesteps is 250000, first's is 400000"):
        pool_rows({"first": first, "other": other_budget})
    annealed = mappo_json(command.format("5") + " --skip-lr-decay", [-50.0])
    with pytest.raises(ValueError, match=r"annealed: its --skip-lr-decay is 1\.0, first's is 0\.0"):
        pool_rows({"first": first, "annealed": annealed})
    # a command without the flag ran at LazyMAPPO's default of its time, which the result records: a run at the
    # default of 0.2 pools with one that named 0.2, not with one that recorded the constant rate
    at_default = {**mappo_json(command.format("0"), [-50.0]), "skip_lr_decay": 0.2}
    named = mappo_json(command.format("0 1") + " --skip-lr-decay 0.2", [-50.0, -52.0])
    rows, settings = pool_rows({"at_default": at_default, "named": named})
    assert len(rows) == 4 and settings["skip_lr_decay"] == 0.2
    with pytest.raises(ValueError, match=r"at_default: its --skip-lr-decay is 0\.2, first's is 0\.0"):
        pool_rows({"first": {**first, "skip_lr_decay": 0.0}, "at_default": at_default})
    # the whole network's decay likewise: a result that records none ran at 0
    whole = mappo_json(command.format("5") + " --lr-decay 0.2", [-50.0])
    with pytest.raises(ValueError, match=r"whole: its --lr-decay is 0\.2, first's is 0\.0"):
        pool_rows({"first": first, "whole": whole})
    recorded = {**mappo_json(command.format("0"), [-50.0]), "lr_decay": 0.2}
    assert pool_rows({"whole": whole, "recorded": recorded})[1]["lr_decay"] == 0.2
    with pytest.raises(ValueError, match=r"no MAPPO row for seeds \[1\]"):
        paired_differences([row for row in rows if (row["model"], row["seed"]) != ("MAPPO", 1)])
    # --seeds keeps the rows of the seeds named, and refuses a seed without rows
    from benchmarks.pool_mappo_runs import only_seeds

    assert {row["seed"] for row in only_seeds(rows, [1])} == {1} and len(only_seeds(rows, [1])) == 2
    with pytest.raises(ValueError, match=r"--seeds: no row of seeds \[7\]"):
        only_seeds(rows, [1, 7])


def test_pooling_only_the_named_lazy_models_leaves_out_the_rows_of_the_others_before_comparing_them():
    from benchmarks.pool_mappo_runs import pool_rows

    command = "python -m benchmarks.mappo_benchmark --agents 5 --seeds {} --targets 0.4 --timesteps 250000"
    old = mappo_json(command.format("0 1"), [-56.0, -60.0])
    new = mappo_json(command.format("0 1"), [-56.0, -60.0])
    for raw, value in ((old, -70.0), (new, -50.0)):  # the same seeds from scratch under two defaults
        raw["rows"] += [
            dict(model="LazyMAPPO scratch", target=0.4, seed=seed, det_return=value, det_skip_ratio=0.45) for seed in (0, 1)
        ]
    with pytest.raises(ValueError, match="different LazyMAPPO scratch rows"):
        pool_rows({"old": old, "new": new})
    rows, _ = pool_rows({"old": old, "new": new}, ["LazyMAPPO fine-tuned"])
    assert sorted({row["model"] for row in rows}) == ["LazyMAPPO fine-tuned", "MAPPO"] and len(rows) == 4
    scratch, _ = pool_rows({"new": new}, ["LazyMAPPO scratch"])
    assert [row["det_return"] for row in scratch if row["model"] != "MAPPO"] == [-50.0, -50.0]
    with pytest.raises(ValueError, match=r"--models: no row of \['LazyMAPPO Scratch'\].*'LazyMAPPO fine-tuned'"):
        pool_rows({"new": new}, ["LazyMAPPO Scratch"])
