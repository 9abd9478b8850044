"""
rl-zoo integration: ``python -m sb3_lazyact.zoo train|enjoy --algo lazy_ppo --env ENV [rl-zoo flags]``.

rl-zoo has no plug-in entry point for algorithms; the documented route is a small launcher that adds the
algorithm to rl-zoo's tables before calling its own ``train()`` / ``enjoy()``. This module registers
``lazy_ppo`` in ``rl_zoo3.utils.ALGOS`` and in rl-zoo's Optuna sampler tables, points ``--conf-file`` at
``zoo_configs/lazy_ppo.yml`` by default, and makes rl-zoo build LazyAct environments correctly:
``frame_stack`` and every ``env_wrapper`` act per primitive step *inside* :class:`LazyActWrapper`
(a ``VecFrameStack`` outside would stack decisions, not frames).

Extra YAML keys for ``lazy_ppo``: LazyPPO's own arguments (``max_skip``, ``target_skip_ratio``,
``alpha_lr``, ...) and ``pretrained_ppo``: the path of a PPO zip (such as one rl-zoo trained) to start from
with :meth:`LazyPPO.from_ppo` (also the ``--pretrained-ppo PATH`` flag, which is merged with the command
line's ``-params``; an explicit ``-params pretrained_ppo:...`` wins).

``-optimize`` for ``lazy_ppo`` scores a trial by :func:`constrained_objective` of the deployed policy
(:func:`sb3_lazyact.evaluate_lazy_policy` on the raw env), not by its return alone; see
:class:`LazyTrialEvalCallback`. ``lazy_mappo`` has no ``-optimize`` (refused with an error).
"""

import copy
import functools
import inspect
import os
import sys
from collections.abc import Callable
from copy import deepcopy
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.utils import LinearSchedule

from sb3_lazyact.common.evaluation import evaluate_lazy_policy
from sb3_lazyact.ppo import LazyPPO

LAZY_ALGOS = ("lazy_ppo",)
LAZY_WRAPPER = "sb3_lazyact.common.wrappers.LazyActWrapper"
# -optimize: a deployed skip ratio this far under the target still counts as meeting it (evaluation noise)
SKIP_RATIO_TOLERANCE = 0.03
# -optimize: subtracted (times 1 + shortfall) from a trial that misses the target; larger than any return gap
CONSTRAINT_PENALTY = 1e9
CONFIG_DIR = Path(__file__).resolve().parent.parent / "zoo_configs"
# rl-zoo's own keys (consumed by its ExperimentManager, not passed to the model)
ZOO_KEYS = {
    "n_envs",
    "n_timesteps",
    "policy",
    "normalize",
    "normalize_kwargs",
    "env_wrapper",
    "vec_env_wrapper",
    "frame_stack",
    "callback",
    "env_kwargs",
    "monitor_kwargs",
    "pretrained_ppo",
}


class ZooLazyPPO(LazyPPO):
    """
    LazyPPO as rl-zoo builds it: with ``pretrained_ppo`` (a PPO zip path) the model is made by
    :meth:`LazyPPO.from_ppo` on the env rl-zoo created, otherwise as usual. Saved models are plain LazyPPO.
    """

    def __new__(cls, *args: Any, pretrained_ppo: str | None = None, **kwargs: Any) -> LazyPPO:  # type: ignore[misc]
        if pretrained_ppo is None:
            return super().__new__(cls)
        kwargs.pop("policy", None)
        env = kwargs.pop("env", args[1] if len(args) > 1 else None)
        return LazyPPO.from_ppo(pretrained_ppo, env=env, **kwargs)

    def __init__(self, *args: Any, pretrained_ppo: str | None = None, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)


def lazy_hyperparams(hyperparams: dict[str, Any], config_name: str = "the config") -> dict[str, Any]:
    """
    Rewrite rl-zoo hyperparameters of a lazy algorithm so that rl-zoo builds the right environment:
    ``frame_stack`` becomes per-primitive-step stacking and :class:`LazyActWrapper` (with the config's
    ``max_skip`` and ``gamma``) is appended to ``env_wrapper``. Unknown keys and configurations that would
    act on decisions instead of primitive steps are rejected.

    :param hyperparams: One env's entry of the YAML
    :param config_name: Name used in error messages
    :return: A new dict for rl-zoo's ExperimentManager / ``create_test_env``
    :raises ValueError: unknown keys, ``VecFrameStack`` as ``vec_env_wrapper``, reward normalisation
    """
    hyperparams = deepcopy(hyperparams)
    allowed = (set(inspect.signature(LazyPPO.__init__).parameters) - {"self", "env", "_init_setup_model"}) | ZOO_KEYS
    unknown = sorted(set(hyperparams) - allowed)
    if unknown:
        raise ValueError(f"unknown hyperparameter(s) {unknown} for lazy_ppo in {config_name}; allowed: {sorted(allowed)}")
    vec_wrappers = hyperparams.get("vec_env_wrapper") or []
    vec_wrappers = vec_wrappers if isinstance(vec_wrappers, list) else [vec_wrappers]
    for wrapper in vec_wrappers:
        name = next(iter(wrapper)) if isinstance(wrapper, dict) else str(wrapper)
        if name.endswith("VecFrameStack"):
            raise ValueError(
                f"vec_env_wrapper {name} in {config_name} would stack decisions, not frames: LazyAct repeats actions "
                "inside each env. Use the frame_stack key instead (it stacks per primitive step inside the env)"
            )
    normalize = hyperparams.get("normalize", False)
    if isinstance(normalize, str):
        normalize = eval(normalize)  # rl-zoo's own convention for this key
    if normalize is True or (isinstance(normalize, dict) and normalize.get("norm_reward", True)):
        raise ValueError(
            f"normalize={hyperparams.get('normalize')!r} in {config_name} normalises rewards with one scalar gamma per "
            "decision, which is wrong when decisions span several steps; use "
            "normalize: \"{'norm_obs': True, 'norm_reward': False}\""
        )
    max_skip = hyperparams.get("max_skip", 9)
    gamma = hyperparams.get("gamma", 0.99)
    wrappers = hyperparams.get("env_wrapper") or []
    wrappers = list(wrappers) if isinstance(wrappers, list) else [wrappers]
    frame_stack = hyperparams.pop("frame_stack", None)
    if frame_stack:
        wrappers.append({"sb3_lazyact.common.env_util.stack_frames_last_axis": {"n_stack": frame_stack}})
    wrappers.append({LAZY_WRAPPER: {"max_skip": max_skip, "gamma": gamma}})
    hyperparams["env_wrapper"] = wrappers
    return hyperparams


def sample_lazy_ppo_params(trial: Any, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """
    Optuna sampler for LazyPPO. ``target_skip_ratio`` (the user's constraint) and ``gamma`` (tied to the
    environment's LazyActWrapper) are not sampled: they stay as in the config. The skip entropy is either none
    (``skip_ent_coef=0.0``, the constructor's default) or an annealed penalty
    ``LinearSchedule(0.0, -skip_entropy_penalty, 1.0)`` with ``skip_entropy_penalty`` in ``[1e-3, 0.1]`` (log),
    the form of :meth:`LazyPPO.from_ppo <sb3_lazyact.LazyPPO.from_ppo>`'s default (penalty 0.01). A bonus (> 0)
    is not in the space: it keeps ``pi_k`` spread, so the sampled policy the constraint binds and the deployed
    one drift apart. The trial's parameters map to LazyPPO's arguments by :func:`convert_lazy_ppo_params`.

    :param trial: Optuna trial
    :param n_actions: Unused (rl-zoo's sampler signature)
    :param n_envs: Env copies: ``batch_size`` is at most ``n_steps * n_envs``
    :param additional_args: Unused
    :return: Hyperparameters for LazyPPO
    """
    sampled: dict[str, Any] = {
        "batch_size_pow": trial.suggest_int("batch_size_pow", 5, 9),
        "n_steps_pow": trial.suggest_int("n_steps_pow", 5, 10),
        "learning_rate": trial.suggest_float("learning_rate", 1e-5, 3e-3, log=True),
        "n_epochs": trial.suggest_categorical("n_epochs", [5, 10, 20]),
        "one_minus_gae_lambda": trial.suggest_float("one_minus_gae_lambda", 0.001, 0.2, log=True),
        "clip_range": trial.suggest_categorical("clip_range", [0.1, 0.2, 0.3]),
        "ent_coef": trial.suggest_float("ent_coef", 1e-8, 0.05, log=True),
        "alpha_lr": trial.suggest_float("alpha_lr", 0.01, 2.0, log=True),
        "alpha_update_interval": trial.suggest_categorical("alpha_update_interval", [25, 50, 100, 200]),
        "skip_entropy": trial.suggest_categorical("skip_entropy", ["none", "annealed_penalty"]),
    }
    if sampled["skip_entropy"] == "annealed_penalty":
        sampled["skip_entropy_penalty"] = trial.suggest_float("skip_entropy_penalty", 1e-3, 0.1, log=True)
    params = convert_lazy_ppo_params(sampled)
    params["batch_size"] = min(params["batch_size"], params["n_steps"] * n_envs)
    return params


def convert_lazy_ppo_params(sampled_params: dict[str, Any]) -> dict[str, Any]:
    """
    The LazyPPO arguments of an Optuna trial's parameters (those :func:`sample_lazy_ppo_params` suggests), as
    rl-zoo's converters map a trial to its algorithm's arguments (``load_trial``, used by ``--trial-id``):
    ``batch_size_pow`` and ``n_steps_pow`` to powers of two, ``one_minus_gae_lambda`` to ``gae_lambda``, and
    ``skip_entropy`` (with ``skip_entropy_penalty``) to ``skip_ent_coef``. Other keys are kept.

    :param sampled_params: The trial's parameters
    :return: Keyword arguments of LazyPPO
    :raises ValueError: an unknown ``skip_entropy`` choice, or ``"annealed_penalty"`` without its penalty
    """
    params = dict(sampled_params)
    for name in ("batch_size", "n_steps"):
        if f"{name}_pow" in params:
            params[name] = 2 ** params.pop(f"{name}_pow")
    if "one_minus_gae_lambda" in params:
        params["gae_lambda"] = 1.0 - params.pop("one_minus_gae_lambda")
    if "skip_entropy" in params:
        choice = params.pop("skip_entropy")
        penalty = params.pop("skip_entropy_penalty", None)
        if choice == "none":
            params["skip_ent_coef"] = 0.0
        elif choice == "annealed_penalty" and penalty is not None:
            params["skip_ent_coef"] = LinearSchedule(0.0, -float(penalty), 1.0)
        else:
            raise ValueError(
                f"skip_entropy must be 'none' or 'annealed_penalty' (with skip_entropy_penalty), got {choice!r} "
                f"with skip_entropy_penalty={penalty!r}"
            )
    return params


def constrained_objective(
    mean_reward: float, skip_ratio: float, target_skip_ratio: float, tolerance: float = SKIP_RATIO_TOLERANCE
) -> float:
    """
    The value ``-optimize`` maximises for a lazy algorithm: lexicographic in (constraint met, return). A trial whose
    deployed skip ratio reaches ``target_skip_ratio - tolerance`` is worth its return; one that falls short by
    ``shortfall = target_skip_ratio - tolerance - skip_ratio > 0`` is worth
    ``mean_reward - CONSTRAINT_PENALTY * (1 + shortfall)``, which ranks it below every trial that meets the target
    (for returns less than ``CONSTRAINT_PENALTY`` apart) and, among the trials that miss it, ranks the closer ones
    first.

    :param mean_reward: Mean undiscounted episode return of the deployed policy (primitive rewards)
    :param skip_ratio: Its skip ratio (fraction of primitive steps without an inference)
    :param target_skip_ratio: eps, the model's ``target_skip_ratio``
    :param tolerance: How far under eps still counts as meeting it
    :return: The trial's objective
    """
    if skip_ratio >= target_skip_ratio - tolerance:
        return float(mean_reward)
    shortfall = target_skip_ratio - tolerance - skip_ratio
    return float(mean_reward - CONSTRAINT_PENALTY * (1.0 + shortfall))


def _lazy_trial_eval_callback() -> type:
    from rl_zoo3.callbacks import TrialEvalCallback
    from stable_baselines3.common.vec_env import VecEnv, sync_envs_normalization

    class LazyTrialEvalCallback(TrialEvalCallback):
        """
        rl-zoo's Optuna evaluation callback for a lazy model: each evaluation runs the deployed policy with
        :func:`sb3_lazyact.evaluate_lazy_policy` on a raw (not LazyAct-wrapped) env from ``make_raw_eval_env``
        (deterministic unless rl-zoo samples, as on Atari) and reports :func:`constrained_objective` of its return and
        skip ratio against the model's ``target_skip_ratio`` to Optuna (for pruning) and as ``last_mean_reward``
        (rl-zoo's trial value). The trial's user attributes ``mean_reward``, ``skip_ratio``, ``target_skip_ratio`` and
        ``constraint_met`` hold the latest evaluation's numbers.

        Evaluations happen every ``eval_freq * n_envs`` primitive steps (rl-zoo's ``n_timesteps / n_evaluations``),
        ``n_evaluations`` times at most: rl-zoo's count of callback calls would be decisions here, and a policy that
        skips would be evaluated fewer times, or never; a last rollout that runs past the budget is not evaluated
        again and again. With a ``log_path``, ``evaluations.npz`` gets ``skip_ratios`` and ``objectives`` beside
        SB3's keys; the best model (by objective) is saved under ``best_model_save_path``.

        :param args: rl-zoo's ``TrialEvalCallback`` arguments; its ``eval_env`` (LazyAct-wrapped, as LazyPPO requires
            of an ``EvalCallback``) is not used
        :param make_raw_eval_env: Returns a new raw evaluation VecEnv (closed after each evaluation)
        :param n_evaluations: The most evaluations to run (None: no limit)
        :param kwargs: rl-zoo's ``TrialEvalCallback`` keyword arguments
        """

        def __init__(
            self, *args: Any, make_raw_eval_env: Callable[[], VecEnv], n_evaluations: int | None = None, **kwargs: Any
        ) -> None:
            super().__init__(*args, **kwargs)
            self.make_raw_eval_env = make_raw_eval_env
            self.n_evaluations = n_evaluations
            self.evaluations_skip_ratios: list[float] = []
            self.evaluations_objectives: list[float] = []
            self.next_evaluation = 0

        def _init_callback(self) -> None:
            super()._init_callback()
            self.next_evaluation = self.eval_freq * self.training_env.num_envs

        def _on_step(self) -> bool:
            done = self.n_evaluations is not None and self.eval_idx >= self.n_evaluations
            if self.eval_freq <= 0 or done or self.num_timesteps < self.next_evaluation:
                return True
            interval = self.eval_freq * self.training_env.num_envs
            self.next_evaluation = (self.num_timesteps // interval + 1) * interval
            raw_env = self.make_raw_eval_env()
            try:
                if self.model.get_vec_normalize_env() is not None:
                    sync_envs_normalization(self.training_env, raw_env)
                result = evaluate_lazy_policy(
                    self.model,
                    raw_env,
                    n_eval_episodes=self.n_eval_episodes,
                    deterministic=self.deterministic,
                    count_flops=False,
                    return_episode_rewards=True,
                )
            finally:
                raw_env.close()
            target = float(self.model.target_skip_ratio)
            objective = constrained_objective(result["mean_reward"], result["skip_ratio"], target)
            self.last_mean_reward = objective
            for key, value in (
                ("mean_reward", result["mean_reward"]),
                ("skip_ratio", result["skip_ratio"]),
                ("target_skip_ratio", target),
                ("constraint_met", result["skip_ratio"] >= target - SKIP_RATIO_TOLERANCE),
            ):
                self.trial.set_user_attr(key, value)
                self.logger.record(f"eval/{key}", float(value))
            self.logger.record("eval/objective", objective)
            if self.log_path is not None:
                self.evaluations_timesteps.append(self.num_timesteps)
                self.evaluations_results.append(result["episode_rewards"])
                self.evaluations_length.append(result["episode_lengths"])
                self.evaluations_skip_ratios.append(result["skip_ratio"])
                self.evaluations_objectives.append(objective)
                np.savez(
                    self.log_path,
                    timesteps=self.evaluations_timesteps,
                    results=self.evaluations_results,
                    ep_lengths=self.evaluations_length,
                    skip_ratios=self.evaluations_skip_ratios,
                    objectives=self.evaluations_objectives,
                )
            if objective > self.best_mean_reward:
                self.best_mean_reward = objective
                if self.best_model_save_path is not None:
                    self.model.save(os.path.join(self.best_model_save_path, "best_model"))
            self.eval_idx += 1
            self.trial.report(objective, self.eval_idx)
            self.is_pruned = self.trial.should_prune()
            return not self.is_pruned

    return LazyTrialEvalCallback


def register() -> None:
    """Add the lazy algorithms to rl-zoo's tables (idempotent)."""
    import rl_zoo3.exp_manager
    import rl_zoo3.hyperparams_opt
    import rl_zoo3.utils

    rl_zoo3.utils.ALGOS["lazy_ppo"] = ZooLazyPPO
    rl_zoo3.hyperparams_opt.HYPERPARAMS_SAMPLER["lazy_ppo"] = sample_lazy_ppo_params
    rl_zoo3.hyperparams_opt.HYPERPARAMS_CONVERTER["lazy_ppo"] = convert_lazy_ppo_params
    try:
        from minatar.gym import register_envs

        register_envs()
    except ImportError:
        pass


def _lazy_experiment_manager() -> type:
    from rl_zoo3.exp_manager import ExperimentManager

    class LazyExperimentManager(ExperimentManager):
        """
        rl-zoo's ExperimentManager, building LazyAct environments for the lazy algorithms. With ``-optimize``,
        rl-zoo's objective evaluates with :class:`LazyTrialEvalCallback` on raw envs (the LazyActWrapper left out),
        so a trial is scored by :func:`constrained_objective`.
        """

        def _preprocess_hyperparams(self, hyperparams: dict[str, Any]):  # type: ignore[no-untyped-def]
            if self.algo in LAZY_ALGOS:
                from rl_zoo3.utils import get_wrapper_class

                hyperparams = lazy_hyperparams(hyperparams, config_name=str(self.config))
                raw_wrappers = [w for w in hyperparams["env_wrapper"] if not (isinstance(w, dict) and LAZY_WRAPPER in w)]
                self.raw_env_wrapper = get_wrapper_class({"env_wrapper": raw_wrappers or None})
            return super()._preprocess_hyperparams(hyperparams)

        def create_raw_eval_env(self) -> Any:
            """
            :return: A new evaluation VecEnv as rl-zoo builds it (``n_eval_envs``, its wrappers and normalisation)
                without the LazyActWrapper, for :func:`sb3_lazyact.evaluate_lazy_policy`
            """
            # a shallow copy with the raw wrappers: Optuna's n_jobs threads share this manager
            raw = copy.copy(self)
            raw.env_wrapper = self.raw_env_wrapper
            return raw.create_envs(self.n_eval_envs, eval_env=True)

        def hyperparameters_optimization(self) -> None:
            if self.algo not in LAZY_ALGOS:
                return super().hyperparameters_optimization()
            import rl_zoo3.exp_manager

            # rl-zoo's objective builds its evaluation callback from this module global
            original = rl_zoo3.exp_manager.TrialEvalCallback
            rl_zoo3.exp_manager.TrialEvalCallback = functools.partial(  # type: ignore[misc]
                _lazy_trial_eval_callback(), make_raw_eval_env=self.create_raw_eval_env, n_evaluations=self.n_evaluations
            )
            try:
                return super().hyperparameters_optimization()
            finally:
                rl_zoo3.exp_manager.TrialEvalCallback = original  # type: ignore[misc]

    return LazyExperimentManager


def _lazy_create_test_env(original: Any) -> Any:
    def create_test_env(env_id: str, *args: Any, hyperparams: dict[str, Any] | None = None, **kwargs: Any) -> Any:
        if hyperparams is not None and "max_skip" in hyperparams:
            hyperparams = lazy_hyperparams(hyperparams, config_name="the saved config.yml")
        return original(env_id, *args, hyperparams=hyperparams, **kwargs)

    return create_test_env


HYPERPARAMS_FLAGS = ("-params", "--hyperparams")


def _add_hyperparams(argv: list[str], entries: list[str]) -> list[str]:
    """
    Add ``KEY:VALUE`` entries to rl-zoo's ``-params`` / ``--hyperparams`` of a command line, merged with the
    user's: rl-zoo keeps only the last occurrence of the flag (its ``StoreDict`` replaces the dict), so the entries
    go at the start of that occurrence, where the user's own entries, read after them, win on a conflict.

    :param argv: rl-zoo's flags
    :param entries: ``KEY:VALUE`` strings
    :return: The new flags
    """
    expanded: list[str] = []
    for token in argv:  # "--hyperparams=a:1" is argparse's form of "--hyperparams a:1"
        flag, separator, value = token.partition("=")
        expanded += [flag, value] if separator and flag in HYPERPARAMS_FLAGS else [token]
    argv = expanded
    positions = [index for index, token in enumerate(argv) if token in HYPERPARAMS_FLAGS]
    if not positions:
        return [*argv, "--hyperparams", *entries]
    last = positions[-1]
    return [*argv[: last + 1], *entries, *argv[last + 1 :]]


def _with_default_config(argv: list[str]) -> list[str]:
    argv = list(argv)
    if "--pretrained-ppo" in argv:
        index = argv.index("--pretrained-ppo")
        path = argv[index + 1] if index + 1 < len(argv) else ""
        if not path or not Path(path).exists():
            raise SystemExit(f"--pretrained-ppo: no such PPO zip: {path!r}")
        del argv[index : index + 2]
        argv = _add_hyperparams(argv, [f"pretrained_ppo:{str(Path(path).resolve())!r}"])
    algo = argv[argv.index("--algo") + 1] if "--algo" in argv else "ppo"
    if algo in LAZY_ALGOS and not ({"-conf", "--conf-file"} & set(argv)):
        argv += ["--conf-file", str(CONFIG_DIR / f"{algo}.yml")]
    return argv


def make_parallel_env_fn(env_id: str, env_kwargs: dict[str, Any] | None = None) -> Any:
    """
    A factory of PettingZoo ParallelEnvs from an id: a module path (``"mpe2.simple_spread_v3"``) or a short name
    looked up in mpe2 and PettingZoo's families (``"simple_spread_v3"``).

    :param env_id: Env id
    :param env_kwargs: Keyword arguments of the module's ``parallel_env``
    :return: A function returning a new ParallelEnv
    :raises ValueError: for an id no package provides
    """
    import importlib

    candidates = (
        [env_id]
        if "." in env_id
        else [f"mpe2.{env_id}"] + [f"pettingzoo.{family}.{env_id}" for family in ("butterfly", "sisl", "classic", "mpe")]
    )
    for name in candidates:
        try:
            module = importlib.import_module(name)
        except ImportError:
            continue
        if hasattr(module, "parallel_env"):
            kwargs = dict(env_kwargs or {})
            return lambda: module.parallel_env(**kwargs)
    raise ValueError(f"unknown multi-agent env {env_id!r}: no module with parallel_env among {candidates}")


def _next_run_folder(log_folder: Path, algo: str, env_id: str) -> Path:
    # rl-zoo's layout: <log folder>/<algo>/<env>_<n>, n one more than the highest existing run
    algo_folder = log_folder / algo
    runs = [int(p.name.rsplit("_", 1)[1]) for p in algo_folder.glob(f"{env_id}_*") if p.name.rsplit("_", 1)[1].isdigit()]
    return algo_folder / f"{env_id}_{max(runs, default=0) + 1}"


def train_lazy_mappo(argv: list[str]) -> Path:
    """
    ``train --algo lazy_mappo``: rl-zoo cannot train multi-agent, so this path reads ``zoo_configs/lazy_mappo.yml``
    (same format: ``n_envs``, ``n_timesteps``, ``policy``, ``env_kwargs`` plus LazyMAPPO's arguments), takes
    rl-zoo's flags (``--env``, ``-n``, ``-f``, ``--seed``, ``-conf``, ``-params``, ``--num-threads``,
    ``--verbose``) and saves in rl-zoo's layout: ``<folder>/lazy_mappo/<env>_<n>/<env>.zip`` with
    ``<env>/config.yml`` and ``<env>/args.yml`` beside it.

    :param argv: The flags
    :return: The run folder
    """
    import argparse

    import torch as th
    import yaml
    from rl_zoo3.utils import StoreDict

    from sb3_lazyact.mappo import LazyMAPPO

    parser = argparse.ArgumentParser(prog="python -m sb3_lazyact.zoo train --algo lazy_mappo")
    parser.add_argument("--algo", default="lazy_mappo", choices=["lazy_mappo"])
    parser.add_argument("--env", default="simple_spread_v3")
    parser.add_argument("-n", "--n-timesteps", type=int, default=-1)
    parser.add_argument("-f", "--log-folder", default="logs")
    parser.add_argument("--seed", type=int, default=-1)
    parser.add_argument("-conf", "--conf-file", default=str(CONFIG_DIR / "lazy_mappo.yml"))
    parser.add_argument("-params", "--hyperparams", nargs="+", action=StoreDict, default={})
    parser.add_argument("--num-threads", type=int, default=-1)
    parser.add_argument("--verbose", type=int, default=1)
    if {"-optimize", "--optimize-hyperparameters"} & set(argv):
        raise SystemExit(
            "-optimize is not supported for --algo lazy_mappo: rl-zoo's Optuna loop builds single-agent envs. "
            "Tune lazy_ppo with -optimize, or set LazyMAPPO's hyperparameters with -params / -conf"
        )
    args = parser.parse_args(argv)
    if args.num_threads > 0:
        th.set_num_threads(args.num_threads)
    with open(args.conf_file) as file:
        configs = yaml.safe_load(file)
    if args.env not in configs and "default" not in configs:
        raise ValueError(f"no hyperparameters for lazy_mappo on {args.env!r} in {args.conf_file} (entries: {sorted(configs)})")
    hyperparams = {**configs.get(args.env, configs.get("default", {})), **args.hyperparams}
    saved_hyperparams = deepcopy(hyperparams)
    allowed = (set(inspect.signature(LazyMAPPO.__init__).parameters) - {"self", "env_fn", "seed", "verbose"}) | {
        "n_timesteps",
        "env_kwargs",
    }
    unknown = sorted(set(hyperparams) - allowed)
    if unknown:
        raise ValueError(f"unknown hyperparameter(s) {unknown} for lazy_mappo in {args.conf_file}; allowed: {sorted(allowed)}")
    n_timesteps = int(args.n_timesteps if args.n_timesteps > 0 else hyperparams.pop("n_timesteps"))
    hyperparams.pop("n_timesteps", None)
    env_fn = make_parallel_env_fn(args.env, hyperparams.pop("env_kwargs", None))
    seed = None if args.seed < 0 else args.seed
    policy = hyperparams.pop("policy", "MlpPolicy")
    model = LazyMAPPO(policy, env_fn, seed=seed, verbose=args.verbose, **hyperparams)
    model.learn(n_timesteps)
    run = _next_run_folder(Path(args.log_folder), "lazy_mappo", args.env)
    (run / args.env).mkdir(parents=True, exist_ok=True)
    model.save(str(run / f"{args.env}.zip"))
    (run / args.env / "config.yml").write_text(yaml.safe_dump(saved_hyperparams))
    (run / args.env / "args.yml").write_text(yaml.safe_dump({**vars(args), "hyperparams": args.hyperparams}))
    print(f"Saving to {run}")
    return run


def main(argv: list[str] | None = None) -> None:
    """
    ``python -m sb3_lazyact.zoo train ...`` runs rl-zoo's ``train`` with the lazy algorithms registered;
    ``enjoy ...`` runs rl-zoo's ``enjoy``.

    :param argv: ``[command, *rl-zoo flags]`` (default: ``sys.argv[1:]``)
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in ("train", "enjoy"):
        raise SystemExit("usage: python -m sb3_lazyact.zoo {train,enjoy} --algo lazy_ppo --env ENV_ID [rl-zoo flags]")
    command, rest = argv[0], argv[1:]
    register()
    saved_argv = sys.argv
    try:
        if command == "train" and "lazy_mappo" in rest:
            train_lazy_mappo(rest)
        elif command == "train":
            import rl_zoo3.train

            rl_zoo3.train.ExperimentManager = _lazy_experiment_manager()  # type: ignore[attr-defined]
            sys.argv = ["train", *_with_default_config(rest)]
            rl_zoo3.train.train()
        else:
            import rl_zoo3.enjoy

            if not isinstance(getattr(rl_zoo3.enjoy.create_test_env, "__wrapped_lazy__", None), bool):
                wrapped = _lazy_create_test_env(rl_zoo3.enjoy.create_test_env)
                wrapped.__wrapped_lazy__ = True  # type: ignore[attr-defined]
                rl_zoo3.enjoy.create_test_env = wrapped
            sys.argv = ["enjoy", *rest]
            rl_zoo3.enjoy.enjoy()
    finally:
        sys.argv = saved_argv


if __name__ == "__main__":
    main()
