"""Baselines to compare LazyAct with: TempoRL's TempoDQN."""

from sb3_lazyact.baselines.buffers import SkipReplayBuffer
from sb3_lazyact.baselines.policies import CnnPolicy, MlpPolicy, SkipQNetwork, TempoDQNPolicy
from sb3_lazyact.baselines.tempo_dqn import TempoDQN

__all__ = ["CnnPolicy", "MlpPolicy", "SkipQNetwork", "SkipReplayBuffer", "TempoDQN", "TempoDQNPolicy"]
