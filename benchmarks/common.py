"""Shared helpers of the benchmark scripts: versions, command line and result files."""

import json
import platform
import sys
from collections.abc import Callable
from importlib import metadata
from pathlib import Path
from typing import Any

RESULTS_DIR = Path(__file__).resolve().parent / "results"
PACKAGES = (
    "sb3-lazyact",
    "stable-baselines3",
    "sb3-contrib",
    "gymnasium",
    "torch",
    "numpy",
    "pettingzoo",
    "mpe2",
    "minatar",
    "ale-py",
    "ray",
)


# The MinAtar CNN of every MinAtar PPO, DQN and IMPALA run of the benchmarks (class, so imported lazily below)
MINATAR_CNN_FEATURES_DIM = 128


def minatar_cnn_policy_kwargs() -> dict[str, Any]:
    """:return: ``policy_kwargs`` of the MinAtar CNN (:class:`sb3_lazyact.MinAtarCNN`, 128 features, no MLP)"""
    from sb3_lazyact import MinAtarCNN

    return dict(
        features_extractor_class=MinAtarCNN, features_extractor_kwargs=dict(features_dim=MINATAR_CNN_FEATURES_DIM), net_arch=[]
    )


# Time limits of tasks whose env has none (MinAtar's episodes can run forever)
MINATAR_MAX_EPISODE_STEPS = 10_000


def make_minatar_breakout(**kwargs: Any) -> Any:
    """MinAtar Breakout with its time limit, registered in whichever process builds it (each Ray actor is one)."""
    import gymnasium as gym
    from minatar.gym import register_envs

    if "MinAtar/Breakout-v1" not in gym.registry:
        register_envs()
    return gym.make("MinAtar/Breakout-v1", max_episode_steps=MINATAR_MAX_EPISODE_STEPS, **kwargs)


def env_source(task: str) -> str | Callable[..., Any]:
    """
    :param task: Gymnasium env id
    :return: What ``make_vec_env`` (or ``make_lazy_vec_env``) builds the task from: the id, or for MinAtar Breakout
        a factory that registers it and sets its time limit
    """
    if task == "MinAtar/Breakout-v1":
        return make_minatar_breakout
    return task


def versions() -> dict[str, str]:
    """:return: Python and package versions"""
    found = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            found[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            found[name] = "not installed"
    return found


def command_line() -> str:
    """:return: The command that is running, as typed"""
    return " ".join(["python", "-m", "benchmarks." + Path(sys.argv[0]).stem, *sys.argv[1:]])


def write_results(name: str, markdown: str, raw: dict[str, Any]) -> tuple[Path, Path]:
    """
    Write ``results/<name>.md`` and ``results/<name>.json``.

    :param name: Base name
    :param markdown: Table and text
    :param raw: Raw numbers (versions and the command are added)
    :return: Both paths
    """
    RESULTS_DIR.mkdir(parents=True, exist_ok=True)
    raw = {"command": command_line(), "versions": versions(), **raw}
    header = f"Command: `{raw['command']}`\n\nVersions: " + ", ".join(f"{k} {v}" for k, v in raw["versions"].items())
    md_path = RESULTS_DIR / f"{name}.md"
    json_path = RESULTS_DIR / f"{name}.json"
    md_path.write_text(markdown.rstrip() + "\n\n" + header + "\n")
    json_path.write_text(json.dumps(raw, indent=2, default=float) + "\n")
    return md_path, json_path


def per_step_ratio(row: dict[str, Any], baseline: dict[str, Any], key: str) -> float:
    """
    :param row: An evaluation row (``evaluate_lazy_policy``'s keys)
    :param baseline: The row of the model to compare with, same task and seed
    :param key: A total over the evaluation, such as ``flops`` or ``inference_seconds``
    :return: ``row``'s ``key`` per primitive step over ``baseline``'s
    """
    return (row[key] / row["steps"]) / (baseline[key] / baseline["steps"])


README = Path(__file__).resolve().parent.parent / "README.md"


def update_readme(section: str, markdown: str) -> bool:
    """
    Replace the README's text between ``<!-- section:start -->`` and ``<!-- section:end -->`` (so that the
    README quotes exactly what the script wrote).

    :param section: Marker name
    :param markdown: New text
    :return: Whether the markers were found
    """
    start, end = f"<!-- {section}:start -->", f"<!-- {section}:end -->"
    text = README.read_text()
    if start not in text or end not in text:
        return False
    head, rest = text.split(start, 1)
    _, tail = rest.split(end, 1)
    README.write_text(f"{head}{start}\n{markdown.rstrip()}\n{end}{tail}")
    return True
