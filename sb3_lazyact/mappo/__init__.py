from sb3_lazyact.mappo.evaluation import evaluate_lazy_mappo
from sb3_lazyact.mappo.mappo import LazyMAPPO
from sb3_lazyact.mappo.policies import LazyMAPPOPolicy
from sb3_lazyact.mappo.vec_env import ParallelEnvPool

__all__ = ["LazyMAPPO", "LazyMAPPOPolicy", "ParallelEnvPool", "evaluate_lazy_mappo"]
