"""The constraint with the defaults: ``LazyPPO.from_ppo(ppo, env, max_skip=9, target_skip_ratio=eps)`` and ``learn``.

Fine-tuned from the shipped rl-zoo PPO baselines (``benchmarks/checkpoints``, ``python -m benchmarks.baselines``), so
no test retrains a PPO. The deployed skip ratio (``evaluate_lazy_policy``, deterministic) must reach eps - 0.03 and
the normalised score ``(S - S_random) / (S_PPO - S_random)`` must stay high.
"""

import pytest
import torch as th

from benchmarks.baselines import load_baseline, zoo_hyperparameters
from benchmarks.constraint_defaults import eval_env, normalised
from sb3_lazyact import LazyPPO, evaluate_lazy_policy, make_lazy_vec_env


def _fine_tune(task: str, eps: float, budget: int, seed: int = 0) -> tuple[LazyPPO, dict, dict]:
    th.set_num_threads(1)
    ppo, record = load_baseline(task)
    n_envs = int(zoo_hyperparameters(task).get("n_envs", 1))
    env = make_lazy_vec_env(task, n_envs=n_envs, max_skip=9, gamma=float(ppo.gamma), seed=seed)
    model = LazyPPO.from_ppo(ppo, env, max_skip=9, target_skip_ratio=eps, seed=seed)
    start = evaluate_lazy_policy(model, eval_env(task, seed), n_eval_episodes=10, count_flops=False)
    model.learn(budget)
    return model, start, record


def _check(model: LazyPPO, task: str, eps: float, record: dict, min_normalised: float) -> dict:
    result = evaluate_lazy_policy(model, eval_env(task, 0), n_eval_episodes=10, count_flops=False)
    score = normalised(result["mean_reward"], record["score_mean"], record["random_score"])
    assert result["skip_ratio"] >= eps - 0.03, result
    assert result["skip_ratio"] <= eps + 0.10, result
    assert score >= min_normalised, (score, result)
    return result


def test_defaults_raise_the_deployed_skip_ratio_on_acrobot():
    # eps 0.7: the start (E[k] = 2.33 everywhere, rounded to 2) deploys a skip ratio of 2/3, under eps - 0.03, so
    # only the multiplier can lift the deployed ratio into the band; the reward alone pulls it down on Acrobot
    model, start, record = _fine_tune("Acrobot-v1", 0.7, budget=40_000)
    assert start["skip_ratio"] < 0.67
    _check(model, "Acrobot-v1", 0.7, record, min_normalised=0.85)


@pytest.mark.slow
@pytest.mark.parametrize(("task", "eps", "budget"), [("LunarLander-v3", 0.5, 200_000), ("CartPole-v1", 0.5, 100_000)])
def test_defaults_hold_the_target_on_two_more_tasks(task, eps, budget):
    model, _, record = _fine_tune(task, eps, budget)
    _check(model, task, eps, record, min_normalised=0.9)


@pytest.mark.slow
@pytest.mark.parametrize(("task", "budget"), [("Pendulum-v1", 100_000), ("MountainCarContinuous-v0", 20_000)])
def test_defaults_hold_the_target_from_a_gsde_ppo(task, budget):
    # held-out continuous-action tasks whose rl-zoo PPO uses gSDE (from_ppo carries it over), eps 0.8
    model, _, record = _fine_tune(task, 0.8, budget)
    assert model.use_sde
    _check(model, task, 0.8, record, min_normalised=0.85)
