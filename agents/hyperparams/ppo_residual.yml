# PPO settings of micropump train with --residual BEST.json (the policy's actions are
# corrections to an open-loop CMA-ES drive, agents/residual.py). RL Baselines3 Zoo format.
# The project's PPO file with a smaller initial exploration: log_std_init -1 (std 0.37 of
# the force bound instead of 1), so that early rollouts stay near the drive being corrected.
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
  policy_kwargs: "dict(net_arch=[64, 64], log_std_init=-1.0)"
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
  policy_kwargs: "dict(net_arch=[64, 64], log_std_init=-1.0)"
