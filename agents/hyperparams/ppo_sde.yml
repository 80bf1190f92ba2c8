# PPO settings with gSDE, state-dependent exploration (RL Baselines3 Zoo format; for
# micropump train ppo --hyperparams THIS_FILE or rl_zoo3 -conf THIS_FILE).
# The project's PPO file (ppo.yml) plus RL Zoo's gSDE recipe: use_sde, a new noise matrix
# every 4 steps, log_std_init -2. On case II this reached 1.47 +- 0.11x the paper's drive
# after 32,768 steps (3 seeds) where ppo.yml reached 1.19x after 65,536 (docs/rl.md). The
# GearPump-v0 entry takes the same values untried.
PeristalticPump-v0:
  n_envs: 16
  n_timesteps: !!float 32768
  policy: 'MlpPolicy'
  normalize: true
  n_steps: 64
  batch_size: 256
  n_epochs: 10
  gamma: 0.99
  gae_lambda: 0.95
  learning_rate: !!float 3e-4
  clip_range: 0.2
  ent_coef: 0.0
  use_sde: true
  sde_sample_freq: 4
  policy_kwargs: "dict(net_arch=[64, 64], log_std_init=-2)"
GearPump-v0:
  n_envs: 8
  n_timesteps: !!float 16384
  policy: 'MlpPolicy'
  normalize: true
  n_steps: 64
  batch_size: 128
  n_epochs: 10
  gamma: 0.99
  gae_lambda: 0.95
  learning_rate: !!float 3e-4
  clip_range: 0.2
  ent_coef: 0.0
  use_sde: true
  sde_sample_freq: 4
  policy_kwargs: "dict(net_arch=[64, 64], log_std_init=-2)"
