from sb3_lazyact.impala.actors import LazyRolloutWorker
from sb3_lazyact.impala.lazy_impala import LazyIMPALA

__all__ = ["LazyIMPALA", "LazyRolloutWorker"]
