from sb3_lazyact.mappo.evaluation import count_actor_flops, evaluate_lazy_mappo, plot_decision_grid
from sb3_lazyact.mappo.mappo import LazyMAPPO
from sb3_lazyact.mappo.policies import LazyMAPPOPolicy
from sb3_lazyact.mappo.vec_env import ParallelEnvPool

__all__ = ["LazyMAPPO", "LazyMAPPOPolicy", "ParallelEnvPool", "count_actor_flops", "evaluate_lazy_mappo", "plot_decision_grid"]
