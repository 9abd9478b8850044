# LazyMAPPO hyperparameters (python -m sb3_lazyact.zoo train --algo lazy_mappo --env ENV_ID), in rl-zoo's
# format. rl-zoo cannot train multi-agent envs, so sb3_lazyact.zoo trains these itself with rl-zoo's flags and
# log layout. Env ids: a module with parallel_env (mpe2 or PettingZoo), e.g. simple_spread_v3.
# Rollout and optimiser settings as in benchmarks/mappo_benchmark.py; the skip head and the multiplier are
# LazyMAPPO's defaults (LazyPPO's rule), with no per-env tuning. n_steps counts decisions per agent: 60 is the benchmark's 100 primitive steps at
# the target, round(100 * (1 - eps)) (decisions_per_rollout in sb3_lazyact/common/semi_mdp.py), and n_epochs 8 the
# benchmark's 5 converted likewise, round(5 / (1 - eps)) (epochs_at_target: the MAPPO's gradient steps per primitive
# step). The paper's multi-agent targets are 0.2 and 0.4: this file uses 0.4; for 0.2 add
#   -params target_skip_ratio:0.2 n_steps:80 n_epochs:6
# The first half of n_timesteps is LazyMAPPO's default pre-training without skipping (pretrain_fraction 0.5 at a
# target above 0), the second half constrained.

simple_spread_v3:
  env_kwargs:
    N: 3
    max_cycles: 25
    continuous_actions: False
  n_envs: 8
  n_timesteps: !!float 2e6
  policy: 'MlpPolicy'
  n_steps: 60
  batch_size: 800
  n_epochs: 8
  learning_rate: !!float 7e-4
  gamma: 0.99
  gae_lambda: 0.95
  ent_coef: 0.01
  normalize_value: True
  max_skip: 2
  target_skip_ratio: 0.4
