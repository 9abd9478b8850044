"""sb3-lazyact: LazyAct for Stable-Baselines3, policies that learn when they may skip running their network."""

from typing import Any

from sb3_lazyact.baselines import TempoDQN
from sb3_lazyact.common.deploy import DeterministicLazyActor, export_lazy_actor, quantize_acting_policy
from sb3_lazyact.common.env_util import make_lazy_atari_env, make_lazy_env, make_lazy_vec_env
from sb3_lazyact.common.evaluation import LazyRunner, count_inference_flops, evaluate_lazy_policy
from sb3_lazyact.common.lagrangian import LagrangianCallback, skip_ratio
from sb3_lazyact.common.torch_layers import MinAtarCNN
from sb3_lazyact.common.wrappers import LazyActWrapper
from sb3_lazyact.ppo import LazyPPO
from sb3_lazyact.version import __version__


def __getattr__(name: str) -> Any:
    # LazyMAPPO needs the multi-agent extra (PettingZoo); import it on first use so that LazyPPO works without it
    if name == "LazyMAPPO":
        try:
            from sb3_lazyact.mappo import LazyMAPPO
        except ModuleNotFoundError as error:
            raise ImportError(
                f"sb3_lazyact.LazyMAPPO needs the multi-agent extra ({error}): pip install 'sb3-lazyact[marl]'"
            ) from error
        return LazyMAPPO
    raise AttributeError(f"module 'sb3_lazyact' has no attribute {name!r}")


__all__ = [
    "DeterministicLazyActor",
    "LagrangianCallback",
    "LazyActWrapper",
    "LazyMAPPO",
    "LazyPPO",
    "LazyRunner",
    "MinAtarCNN",
    "TempoDQN",
    "__version__",
    "count_inference_flops",
    "evaluate_lazy_policy",
    "export_lazy_actor",
    "make_lazy_atari_env",
    "make_lazy_env",
    "make_lazy_vec_env",
    "quantize_acting_policy",
    "skip_ratio",
]
