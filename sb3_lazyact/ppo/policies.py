from sb3_lazyact.common.policies import (
    LazyActorCriticCnnPolicy,
    LazyActorCriticPolicy,
    LazyMultiInputActorCriticPolicy,
)

MlpPolicy = LazyActorCriticPolicy
CnnPolicy = LazyActorCriticCnnPolicy
MultiInputPolicy = LazyMultiInputActorCriticPolicy
