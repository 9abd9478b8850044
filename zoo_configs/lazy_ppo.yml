# rl-zoo hyperparameters for LazyPPO (python -m sb3_lazyact.zoo train --algo lazy_ppo --env ENV_ID).
# rl-zoo's keys as usual; LazyPPO's own keys beside them. n_timesteps counts primitive environment steps;
# n_steps counts decisions per env and rollout. frame_stack and env_wrapper act per primitive step inside
# the LazyActWrapper (the launcher appends it with max_skip and gamma). Add pretrained_ppo: PATH (or the
# --pretrained-ppo flag) to fine-tune a PPO checkpoint with LazyPPO.from_ppo instead of training from scratch.

CartPole-v1:
  n_envs: 8
  n_timesteps: !!float 1e5
  policy: 'MlpPolicy'
  n_steps: 64
  batch_size: 256
  gae_lambda: 0.8
  gamma: 0.98
  n_epochs: 10
  learning_rate: !!float 1e-3
  clip_range: 0.2
  max_skip: 9
  target_skip_ratio: 0.8

Acrobot-v1:
  n_envs: 16
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'
  n_steps: 256
  batch_size: 256
  gae_lambda: 0.94
  gamma: 0.99
  n_epochs: 4
  ent_coef: 0.0
  max_skip: 9
  target_skip_ratio: 0.8

LunarLander-v3:
  n_envs: 16
  n_timesteps: !!float 1e6
  policy: 'MlpPolicy'
  n_steps: 1024
  batch_size: 64
  gae_lambda: 0.98
  gamma: 0.999
  n_epochs: 4
  ent_coef: 0.01
  max_skip: 9
  target_skip_ratio: 0.8

MinAtar/Breakout-v1:
  n_envs: 8
  n_timesteps: !!float 3e6
  policy: 'CnnPolicy'
  policy_kwargs: "dict(features_extractor_class=__import__('sb3_lazyact.common.torch_layers', fromlist=['MinAtarCNN']).MinAtarCNN)"
  n_steps: 128
  batch_size: 256
  n_epochs: 4
  learning_rate: !!float 2.5e-4
  clip_range: 0.1
  ent_coef: 0.01
  vf_coef: 0.5
  max_skip: 9
  target_skip_ratio: 0.8

# The paper's six Atari games (Alien, BankHeist, BeamRider, Breakout, Pong, Riverraid) use this entry,
# e.g. --env BreakoutNoFrameskip-v4. AtariWrapper and the 4-frame stack run per primitive step inside
# the LazyActWrapper; each primitive step is 4 emulator frames (AtariWrapper's frame skip).
atari:
  env_wrapper:
    - stable_baselines3.common.atari_wrappers.AtariWrapper
  frame_stack: 4
  policy: 'CnnPolicy'
  n_envs: 8
  n_steps: 128
  n_epochs: 4
  batch_size: 256
  n_timesteps: !!float 1e7
  learning_rate: lin_2.5e-4
  clip_range: lin_0.1
  vf_coef: 0.5
  ent_coef: 0.01
  max_skip: 9
  target_skip_ratio: 0.8
