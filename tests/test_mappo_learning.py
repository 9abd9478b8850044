"""LazyMAPPO learning on MPE simple_spread_v3: a short CI test (3 agents) and a slow one (5 agents)."""

import pytest
import torch as th
from mpe2 import simple_spread_v3

from sb3_lazyact import LazyMAPPO
from sb3_lazyact.common.semi_mdp import decisions_per_rollout
from sb3_lazyact.mappo import evaluate_lazy_mappo

# benchmarks/mappo_benchmark.py's MAPPO hyperparameters (none of the skip head or the multiplier: those are the
# defaults); its rollout of 100 primitive steps per agent is converted to decisions at the target, and its 5 epochs
# are LazyMAPPO's default n_epochs, converted likewise (epochs_at_target), so that the default pre-training
# (half the budget) runs the benchmark's MAPPO
TRAIN_KWARGS = dict(n_envs=8, batch_size=800, learning_rate=7e-4)
PRIMITIVE_N_STEPS = 100


def spread(n_agents: int):
    return lambda: simple_spread_v3.parallel_env(N=n_agents, max_cycles=25, continuous_actions=False)


def train_and_evaluate(n_agents: int, target: float, timesteps: int) -> tuple[float, float, float]:
    th.set_num_threads(1)
    model = LazyMAPPO(
        "MlpPolicy",
        spread(n_agents),
        max_skip=2,
        target_skip_ratio=target,
        seed=0,
        n_steps=decisions_per_rollout(PRIMITIVE_N_STEPS, target),
        **TRAIN_KWARGS,
    )
    untrained = evaluate_lazy_mappo(model, spread(n_agents), n_eval_episodes=50, seed=1000)["mean_reward"]
    model.learn(timesteps)
    result = evaluate_lazy_mappo(model, spread(n_agents), n_eval_episodes=50, seed=1000)
    return untrained, result["mean_reward"], result["skip_ratio"]


def test_lazy_mappo_learns_simple_spread_and_skips_as_asked():
    # 120k primitive steps (about a minute): a broken reward or cost path leaves the return near the untrained
    # policy's (about -110) or the skip ratio near 0
    untrained, trained, skip = train_and_evaluate(3, 0.4, 120_000)
    assert trained > untrained + 25, (untrained, trained)
    assert skip >= 0.35, skip


@pytest.mark.slow
def test_lazy_mappo_with_five_agents_follows_the_target():
    untrained, trained, skip = train_and_evaluate(5, 0.4, 250_000)
    assert trained > untrained + 40, (untrained, trained)
    assert skip >= 0.35, skip
