"""
Pool the seeds of several ``benchmarks.mappo_benchmark`` results of the same settings into one table, with each
lazy model's paired difference to the MAPPO of the same seed and that difference's standard error.

The MAPPO, fine-tuned and from-scratch rows of one seed are deterministic (they reproduce to the last digit from run
to run), so results that ran different seeds of the same settings pool into one larger run: a ``--scratch-only`` run,
its ``--mappo-rows`` result and a later run of further seeds. The results must share ``--agents``, ``--timesteps``,
``--set``, ``--det-episodes``, ``--skip-entropy-anneal`` and ``--skip-lr-decay``; a row present in two of them (the
MAPPO rows a ``--scratch-only`` run copies) must be the same in both.

Per lazy model and target, over the seeds that have both it and a MAPPO row: the mean return against MAPPO's,
``(lazy - MAPPO) / |MAPPO|`` (the benchmark's 'vs MAPPO'), the standard deviation of the per-seed differences, the
standard error of their mean (``std / sqrt(n)``, ddof 1) in returns and in percent of MAPPO's return, the interval of
two standard errors, and whether every seed's deterministic skip ratio is in the band ``[eps - 0.03, eps + 0.10]``.
``--models`` pools only the lazy models it names (the MAPPO rows always), e.g. the fine-tuned rows of results whose
rows from scratch were trained under different defaults.

    python -m benchmarks.pool_mappo_runs benchmarks/results/mappo_spread3_epochs.json \\
        benchmarks/results/mappo_spread3_epochs_scratch.json benchmarks/results/mappo_spread3_epochs_seeds5to10.json \\
        --name mappo_spread3_eps04_pooled

Writes ``results/<name>.md`` and ``.json``.
"""

import argparse
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import write_results
from benchmarks.compare_runs import NOISE_FACTOR  # the interval reported is the mean difference +- this many SE
from benchmarks.constraint_defaults import BAND_ABOVE, BAND_BELOW  # the deployed skip ratio's band (issue 13)

SETTINGS = ("agents", "timesteps", "set", "det_episodes", "skip_entropy_anneal", "skip_lr_decay", "lr_decay")


def pool_rows(raws: dict[str, dict[str, Any]], models: list[str] | None = None) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """
    :param raws: Per file name, a ``benchmarks.mappo_benchmark`` JSON
    :param models: The lazy models to pool (e.g. ``["LazyMAPPO fine-tuned"]``), the MAPPO rows always; None: all.
        The rows of the others are left out before any comparison, so results that hold different rows of a model
        left out (one trained under an earlier default) still pool
    :return: The union of their rows (one per model, target and seed) and their shared settings
    :raises ValueError: two results differ in a setting, or hold different rows for the same model, target and seed;
        a model named in ``models`` has no row in any result
    """
    from benchmarks.mappo_benchmark import result_arguments

    settings: dict[str, Any] | None = None
    first_name = ""
    pooled: dict[tuple[str, float, int], dict[str, Any]] = {}
    origin: dict[tuple[str, float, int], str] = {}
    for name, raw in raws.items():
        args = result_arguments(raw)
        these = {key: getattr(args, key) for key in SETTINGS}
        if settings is None:
            settings, first_name = these, name
        for key in SETTINGS:
            if these[key] != settings[key]:
                flag = "--" + key.replace("_", "-")
                raise ValueError(f"{name}: its {flag} is {these[key]!r}, {first_name}'s is {settings[key]!r}")
        for row in raw["rows"]:
            if models is not None and row["model"] != "MAPPO" and row["model"] not in models:
                continue
            key = (row["model"], float(row["target"]), int(row["seed"]))
            if key in pooled:
                earlier = pooled[key]
                if (earlier["det_return"], earlier["det_skip_ratio"]) != (row["det_return"], row["det_skip_ratio"]):
                    raise ValueError(
                        f"{name} and {origin[key]} hold different {key[0]} rows for target {key[1]}, seed {key[2]}: "
                        f"return {row['det_return']} against {earlier['det_return']}"
                    )
                continue
            pooled[key] = row
            origin[key] = name
    if settings is None:
        raise ValueError("no result given")
    absent = sorted(set(models or []) - {model for model, _, _ in pooled})
    if absent:
        found = sorted({row["model"] for raw in raws.values() for row in raw["rows"]} - {"MAPPO"})
        raise ValueError(f"--models: no row of {absent} in the results given; their lazy models are {found}")
    rows = [pooled[key] for key in sorted(pooled, key=lambda key: (key[0] != "MAPPO", key[0], key[1], key[2]))]
    return rows, settings


def only_seeds(rows: list[dict[str, Any]], seeds: list[int]) -> list[dict[str, Any]]:
    """
    :param rows: Pooled rows (``pool_rows``)
    :param seeds: The seeds to keep (e.g. those another pooled result covers, for a comparison on the same seeds)
    :return: The rows of those seeds
    :raises ValueError: a seed has no row
    """
    kept = set(seeds)
    absent = sorted(kept - {int(row["seed"]) for row in rows})
    if absent:
        raise ValueError(f"--seeds: no row of seeds {absent} in the results given")
    return [row for row in rows if int(row["seed"]) in kept]


def paired_differences(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """
    :param rows: Pooled rows (``pool_rows``)
    :return: Per lazy model and target: its seeds, its and MAPPO's mean return over them, the per-seed differences'
        mean, standard deviation and standard error (in returns and relative to MAPPO's mean), and the skip band
    :raises ValueError: a lazy row has no MAPPO row of its seed
    """
    mappo = {row["seed"]: row["det_return"] for row in rows if row["model"] == "MAPPO"}
    groups: dict[tuple[str, float], list[dict[str, Any]]] = {}
    for row in rows:
        if row["model"] != "MAPPO":
            groups.setdefault((row["model"], float(row["target"])), []).append(row)
    records = []
    for (model, target), group in groups.items():
        missing = sorted(row["seed"] for row in group if row["seed"] not in mappo)
        if missing:
            raise ValueError(f"{model} at target {target}: no MAPPO row for seeds {missing}")
        seeds = [row["seed"] for row in group]
        differences = np.array([row["det_return"] - mappo[row["seed"]] for row in group])
        baseline = float(np.mean([mappo[seed] for seed in seeds]))
        std = float(np.std(differences, ddof=1)) if len(seeds) > 1 else float("nan")
        standard_error = std / math.sqrt(len(seeds))
        skip = [row["det_skip_ratio"] for row in group]
        records.append(
            dict(
                model=model,
                target=target,
                seeds=seeds,
                mean_return=float(np.mean([row["det_return"] for row in group])),
                mappo_mean_return=baseline,
                mean_difference=float(np.mean(differences)),
                difference_std=std,
                standard_error=standard_error,
                relative=float(np.mean(differences)) / abs(baseline),
                relative_standard_error=standard_error / abs(baseline),
                skip_min=min(skip),
                skip_mean=float(np.mean(skip)),
                skip_max=max(skip),
                in_band=all(target - BAND_BELOW <= value <= target + BAND_ABOVE for value in skip),
            )
        )
    return records


def markdown(
    rows: list[dict[str, Any]],
    records: list[dict[str, Any]],
    settings: dict[str, Any],
    files: list[str],
    seeds: list[int] | None = None,
) -> str:
    """:return: The per-seed table and the paired-difference table (``seeds``: those ``--seeds`` kept, or None)"""
    only = "" if seeds is None else f" (seeds {', '.join(map(str, sorted(seeds)))} only)"
    lines = [
        f"simple_spread_v3 N={settings['agents']}, budget {settings['timesteps']} primitive steps per model, "
        f"{settings['det_episodes']} deterministic evaluation episodes per model; the seeds of {', '.join(files)} "
        f"pooled{only}. 'vs MAPPO' is (return - MAPPO's) / |MAPPO's| over the same seeds, + is better; SE is the standard "
        f"error of the mean per-seed difference; the interval is +- {NOISE_FACTOR:g} SE.",
        "",
        "| model | target | seed | det. return | det. skip ratio | alpha |",
        "|---|---|---|---|---|---|",
    ]
    for row in rows:
        lines.append(
            f"| {row['model']} | {row['target']} | {row['seed']} | {row['det_return']:.2f} | "
            f"{row['det_skip_ratio']:.3f} | {row['alpha']:.3f} |"
        )
    lines += [
        "",
        "| model | target | seeds | det. return | MAPPO, same seeds | vs MAPPO | SE | interval | "
        "per-seed difference std | det. skip ratio min / mean / max | in band |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for record in records:
        low = record["relative"] - NOISE_FACTOR * record["relative_standard_error"]
        high = record["relative"] + NOISE_FACTOR * record["relative_standard_error"]
        lines.append(
            f"| {record['model']} | {record['target']} | {len(record['seeds'])} | {record['mean_return']:.2f} | "
            f"{record['mappo_mean_return']:.2f} | {record['relative']:+.1%} | {record['relative_standard_error']:.1%} "
            f"({record['standard_error']:.2f}) | [{low:+.1%}, {high:+.1%}] | {record['difference_std']:.2f} | "
            f"{record['skip_min']:.3f} / {record['skip_mean']:.3f} / {record['skip_max']:.3f} | "
            f"{'yes' if record['in_band'] else 'no'} |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("results", type=Path, nargs="+", help="benchmarks.mappo_benchmark JSON files of one setting")
    parser.add_argument("--name", required=True, help="base name of the result files")
    parser.add_argument(
        "--models",
        nargs="+",
        default=None,
        help="pool only these lazy models (e.g. 'LazyMAPPO fine-tuned'; the MAPPO rows always; default: all)",
    )
    parser.add_argument(
        "--seeds",
        type=int,
        nargs="+",
        default=None,
        help="pool only these seeds (default: every seed of the results)",
    )
    args = parser.parse_args()
    raws = {str(path): json.loads(path.read_text()) for path in args.results}
    rows, settings = pool_rows(raws, args.models)
    if args.seeds is not None:
        rows = only_seeds(rows, args.seeds)
    records = paired_differences(rows)
    text = markdown(rows, records, settings, [path.name for path in args.results], args.seeds)
    print(text)
    md_path, _ = write_results(
        args.name, text, dict(files=list(raws), settings=settings, rows=rows, paired_differences=records)
    )
    print(f"wrote {md_path}")


if __name__ == "__main__":
    main()
