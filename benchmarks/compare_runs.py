"""
Does a second run of the benchmark suite reproduce the first within seed noise?

For every cell of the two runs' JSON files (single-agent: task and model; multi-agent: agents, model and target) it
compares the mean deterministic score and skip ratio over seeds, and for single-agent models also the two wall-clock
measurements: the inference time ratio against PPO (P+F) and LazyPPO's training throughput against PPO's. A
difference counts as within seed noise when it is at most twice its standard error,
``2 * sqrt(std_a^2 / n_a + std_b^2 / n_b)`` (the seed-to-seed standard deviations of the two runs). It also reports
the largest per-seed difference, which is 0 where a seed trained the same model twice.

    python -m benchmarks.compare_runs benchmarks/results/suite_quick.json benchmarks/results/suite_quick_rerun.json

A ``benchmarks.mappo_benchmark`` result (``mappo_spread3.json``) is read as one multi-agent group, its number of
agents and budget taken from the command that wrote it; two such runs must share both:

    python -m benchmarks.compare_runs benchmarks/results/mappo_spread5.json benchmarks/results/mappo_spread5_eval_measure.json

Writes ``results/<name>.md`` and ``.json`` (default name: ``<first>_reproducibility``).
"""

import argparse
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import per_step_ratio, write_results

NOISE_FACTOR = 2.0  # a difference of at most this many standard errors is within seed noise


def mappo_benchmark_settings(raw: dict[str, Any]) -> tuple[int, int]:
    """
    :param raw: A ``benchmarks.mappo_benchmark`` JSON
    :return: Its number of agents and its primitive-step budget per model, read from the command that wrote it
    """
    from benchmarks.mappo_benchmark import result_arguments

    args = result_arguments(raw)
    return int(args.agents), int(args.timesteps)


def multi_agent_groups(raw: dict[str, Any]) -> list[dict[str, Any]]:
    """
    :param raw: A suite JSON or a ``benchmarks.mappo_benchmark`` JSON
    :return: Its multi-agent groups (``agents`` and ``rows``): a mappo_benchmark run is one group
    """
    if "multi_agent" in raw:
        return raw["multi_agent"]
    if "rows" in raw:
        return [dict(agents=mappo_benchmark_settings(raw)[0], rows=raw["rows"])]
    return []


def cells(raw: dict[str, Any]) -> dict[tuple[str, str, str], dict[int, float]]:
    """
    :param raw: A suite JSON or a ``benchmarks.mappo_benchmark`` JSON
    :return: Per (setting, model, metric), the value of each seed
    """
    found: dict[tuple[str, str, str], dict[int, float]] = {}
    for result in raw.get("single_agent", []):
        baseline = next(row for row in result["rows"] if row["model"] == "PPO (P+F)")
        for row in result["rows"]:
            for metric, key in (("score", "mean_reward"), ("skip ratio", "skip_ratio")):
                found.setdefault((row["task"], row["model"], metric), {})[row["seed"]] = float(row[key])
            if row is not baseline:
                # wall-clock measurements: the network time per primitive step relative to PPO (P+F)'s
                time_ratio = per_step_ratio(row, baseline, "inference_seconds")
                found.setdefault((row["task"], row["model"], "time ratio"), {})[row["seed"]] = float(time_ratio)
        for model, ratio in result["throughput"].items():
            found.setdefault((result["task"], model, "training throughput"), {})[result["seed"]] = float(ratio)
    for group in multi_agent_groups(raw):
        setting = f"simple_spread N={group['agents']}"
        for row in group["rows"]:
            model = row["model"] if row["model"] == "MAPPO" else f"{row['model']} {row['target']}"
            for metric, key in (("score", "det_return"), ("skip ratio", "det_skip_ratio")):
                found.setdefault((setting, model, metric), {})[row["seed"]] = float(row[key])
    return found


def compare(first: dict[str, Any], second: dict[str, Any]) -> list[dict[str, Any]]:
    """:return: One record per cell present in both runs"""
    cells_a, cells_b = cells(first), cells(second)
    records = []
    for key, seeds_a in cells_a.items():
        if key not in cells_b:
            continue
        seeds_b = cells_b[key]
        a, b = np.array(list(seeds_a.values())), np.array(list(seeds_b.values()))
        difference = float(b.mean() - a.mean())
        std_a = float(a.std(ddof=1)) if len(a) > 1 else 0.0
        std_b = float(b.std(ddof=1)) if len(b) > 1 else 0.0
        standard_error = math.sqrt(std_a**2 / len(a) + std_b**2 / len(b))
        shared = sorted(set(seeds_a) & set(seeds_b))
        records.append(
            dict(
                setting=key[0],
                model=key[1],
                metric=key[2],
                seeds=shared,
                mean_a=float(a.mean()),
                mean_b=float(b.mean()),
                std_a=std_a,
                std_b=std_b,
                difference=difference,
                standard_error=standard_error,
                max_seed_difference=max((abs(seeds_b[s] - seeds_a[s]) for s in shared), default=float("nan")),
                within_noise=abs(difference) <= NOISE_FACTOR * standard_error + 1e-9,
            )
        )
    return records


def markdown(records: list[dict[str, Any]], path_a: Path, path_b: Path) -> str:
    """:return: The table and the summary lines"""
    within = sum(record["within_noise"] for record in records)
    identical = sum(record["max_seed_difference"] == 0.0 for record in records)
    lines = [
        f"# Reproducibility: `{path_a.name}` (run A) against `{path_b.name}` (run B)",
        "",
        f"Mean over seeds of each cell's deterministic score and skip ratio, and of the wall-clock ratios (network time "
        "per primitive step against PPO (P+F), training steps per second against PPO), which depend on the machine's "
        "load as well as on the seed. Within seed noise: |B - A| <= "
        f"{NOISE_FACTOR:g} x the standard error of the difference (from the seed-to-seed std of both runs). "
        "'max per-seed diff.' is the largest |B - A| of one seed: 0 means that seed trained the same model twice.",
        "",
        f"**{within} of {len(records)} cells are within seed noise; {identical} are identical seed for seed.**",
        "",
        "| setting | model | metric | run A mean (std) | run B mean (std) | B - A | 2 x std. error | max per-seed diff. "
        "| within noise |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in records:
        lines.append(
            f"| {r['setting']} | {r['model']} | {r['metric']} | {r['mean_a']:.3f} ({r['std_a']:.3f}) | "
            f"{r['mean_b']:.3f} ({r['std_b']:.3f}) | {r['difference']:+.3f} | {NOISE_FACTOR * r['standard_error']:.3f} | "
            f"{r['max_seed_difference']:.3f} | {'yes' if r['within_noise'] else '**no**'} |"
        )
    outside = [r for r in records if not r["within_noise"]]
    if outside:
        lines += ["", "Outside seed noise:"]
        lines += [f"- {r['setting']}, {r['model']}, {r['metric']}: {r['mean_a']:.3f} -> {r['mean_b']:.3f}" for r in outside]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("first", type=Path, help="run A: a suite JSON or a mappo_benchmark JSON")
    parser.add_argument("second", type=Path, help="run B: a JSON of the same kind and profile")
    parser.add_argument("--name", default=None, help="base name of the result files")
    args = parser.parse_args()
    first, second = json.loads(args.first.read_text()), json.loads(args.second.read_text())
    for key in ("profile", "seeds", "budgets"):
        if first.get(key) != second.get(key):
            raise SystemExit(f"the runs differ in {key!r}: {first.get(key)!r} against {second.get(key)!r}")
    if ("rows" in first) != ("rows" in second):
        raise SystemExit("one run is a suite JSON and the other a benchmarks.mappo_benchmark JSON")
    if "rows" in first:
        settings_a, settings_b = mappo_benchmark_settings(first), mappo_benchmark_settings(second)
        if settings_a != settings_b:
            raise SystemExit(f"the mappo_benchmark runs differ in (agents, timesteps): {settings_a} against {settings_b}")
    records = compare(first, second)
    text = markdown(records, args.first, args.second)
    print(text)
    raw = dict(run_a=str(args.first), run_b=str(args.second), noise_factor=NOISE_FACTOR, cells=records)
    write_results(args.name or f"{args.first.stem}_reproducibility", text, raw)


if __name__ == "__main__":
    main()
