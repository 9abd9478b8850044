"""
Learning on CartPole-v1: a PPO pre-trained without skipping is converted with ``LazyPPO.from_ppo`` and
fine-tuned under a skip target. The fast tests run in CI; the 100k-step fine-tuning of the benchmark is behind
the ``slow`` marker (``pytest -m slow``) and its numbers across seeds are in
benchmarks/results/cartpole_finetune.md.
"""

import gymnasium as gym
import pytest

from benchmarks.baselines import load_baseline
from benchmarks.cartpole_finetune import eval_env
from sb3_lazyact import evaluate_lazy_policy, skip_ratio
from sb3_lazyact.quickstart import ENV_ID, PRETRAIN_KWARGS, finetune_lazy


@pytest.fixture(scope="module")
def pretrained():
    # The shipped CartPole baseline was trained with rl-zoo's hyperparameters, which are quickstart.pretrain_ppo's,
    # on the same budget and seed (loading it saves CI the 80 s of training). Its weights equalled those of
    # pretrain_ppo(100_000, seed=0) on the machine that trained it; on another CPU they differ (both score 500)
    ppo, record = load_baseline(ENV_ID, seed=0)
    assert record["budget"] == 100_000 and record["hyperparameters"]["gamma"] == str(PRETRAIN_KWARGS["gamma"])
    result = evaluate_lazy_policy(ppo, gym.make(ENV_ID), n_eval_episodes=10, count_flops=False)
    assert result["mean_reward"] >= 475, "pre-training must solve CartPole first"
    return ppo


def test_recipe_fine_tunes_the_converted_ppo_to_a_lazy_policy(pretrained):
    # The recipe sets PPO settings only: the skip head starts at the target (from_ppo's default), so the converted
    # policy skips about 0.8 of the states from the start while holding the PPO's actions, which CartPole does not
    # survive; fine-tuning must learn to act under the constraint without leaving it
    model = finetune_lazy(pretrained, target_skip_ratio=0.8, total_timesteps=0, seed=0)
    start = evaluate_lazy_policy(model, eval_env(seed=0), n_eval_episodes=10, count_flops=False)
    assert 0.75 <= start["skip_ratio"] <= 0.85 and start["mean_reward"] < 100
    model.learn(100_000)
    result = evaluate_lazy_policy(model, eval_env(seed=0), n_eval_episodes=10, count_flops=False)
    assert result["skip_ratio"] >= 0.77, "the deployed policy meets the target (eps - 0.03)"
    assert skip_ratio(model.rollout_buffer.primitive_steps.flatten()) >= 0.77, "so does the trained one"
    # 500 in the benchmark's runs of this seed; a policy that has not learned to act under skipping scores under 100
    assert result["mean_reward"] >= 150


@pytest.mark.slow
@pytest.mark.parametrize("target, min_skip_ratio, min_return", [(0.8, 0.77, 400), (0.5, 0.47, 475)])
def test_recipe_holds_the_target_and_the_score(pretrained, target, min_skip_ratio, min_return):
    # benchmarks/cartpole_finetune.py's fine-tuning and evaluation of seed 0, from the shipped PPO. At 0.5 this is the
    # LazyPPO issue's bar (475). At 0.8 the PPO-only recipe meets that bar on 3 of 10 seeds of the benchmark (README):
    # this run scores 469.8 at 0.812 on these 20 episodes (459.1 with skip_ent_coef=0, before from_ppo's annealed
    # penalty), and the test guards that, not the bar it misses
    model = finetune_lazy(pretrained, target_skip_ratio=target, total_timesteps=100_000, seed=0)
    result = evaluate_lazy_policy(model, eval_env(seed=0), n_eval_episodes=20, count_flops=False)
    assert result["skip_ratio"] >= min_skip_ratio, "the deployed policy meets the target (eps - 0.03)"
    assert result["mean_reward"] >= min_return


def test_reward_alone_teaches_the_skip_head_when_skipping_costs_return():
    # TargetEnv pays 1 for matching a fresh random sign each step, so every repeated step earns 0.5 on
    # average: an unconstrained learner must learn to stop skipping (k = 0), starting from a uniform skip head
    from sb3_lazyact import LazyPPO, make_lazy_vec_env

    from .envs import TargetEnv

    env = make_lazy_vec_env(TargetEnv, n_envs=4, max_skip=4, gamma=0.9, seed=0)
    model = LazyPPO(
        "MlpPolicy",
        env,
        max_skip=4,
        gamma=0.9,
        n_steps=64,
        batch_size=64,
        skip_lr_scale=5.0,
        seed=0,
        policy_kwargs=dict(initial_no_skip_prob=None),  # SB3's orthogonal init: nearly uniform over k
    )
    start = evaluate_lazy_policy(model, TargetEnv(), n_eval_episodes=5, count_flops=False, deterministic=False)
    assert start["skip_ratio"] > 0.5
    model.learn(80_000)
    result = evaluate_lazy_policy(model, TargetEnv(), n_eval_episodes=20, count_flops=False)
    assert result["skip_ratio"] < 0.1
    assert result["mean_reward"] >= 47


def test_constraint_pushes_the_skip_ratio_up_against_the_reward():
    # On TargetEnv every repeated step earns 0.5 instead of 1 on average, so the reward alone teaches k = 0 (the
    # test above); starting from a skip head that skips almost nothing, only the multiplier can raise the ratio
    from stable_baselines3.common.callbacks import BaseCallback

    from sb3_lazyact import LazyPPO, make_lazy_vec_env

    from .envs import TargetEnv

    class AlphaTrace(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.alphas: list[float] = []

        def _on_step(self) -> bool:
            return True

        def _on_rollout_end(self) -> None:
            self.alphas.append(self.model.alpha)

    env = make_lazy_vec_env(TargetEnv, n_envs=4, max_skip=4, gamma=0.9, seed=0)
    model = LazyPPO(
        "MlpPolicy",
        env,
        max_skip=4,
        gamma=0.9,
        n_steps=64,
        batch_size=64,
        skip_lr_scale=5.0,
        target_skip_ratio=0.5,
        alpha_lr=0.5,
        # the paper's one-sided constraint (alpha >= 0): under the default band the deployed ratio overshoots the
        # band on this env, whose reward opposes every skip, alpha goes negative and the ratio collapses, ending
        # the run at 0.0-0.475 (measured; see the README's constraint section)
        skip_ratio_tolerance=None,
        policy_kwargs=dict(initial_no_skip_prob=0.98),
        seed=0,
    )
    start = evaluate_lazy_policy(model, TargetEnv(), n_eval_episodes=5, count_flops=False, deterministic=False)
    assert start["skip_ratio"] < 0.1
    trace = AlphaTrace()
    model.learn(40_000, callback=trace)
    result = evaluate_lazy_policy(model, TargetEnv(), n_eval_episodes=20, count_flops=False)
    assert max(trace.alphas) > 0.1, "the multiplier rose while the skip ratio was under the target"
    assert result["skip_ratio"] >= 0.45
    # random actions earn 25 per episode; the best policy at a skip ratio of 0.5 earns 37.5
    assert result["mean_reward"] >= 30
