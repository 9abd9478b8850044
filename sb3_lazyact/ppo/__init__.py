from sb3_lazyact.ppo.lazy_ppo import LazyPPO
from sb3_lazyact.ppo.policies import CnnPolicy, MlpPolicy, MultiInputPolicy

__all__ = ["CnnPolicy", "LazyPPO", "MlpPolicy", "MultiInputPolicy"]
