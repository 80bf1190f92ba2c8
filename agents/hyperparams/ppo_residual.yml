# PPO settings of micropump train with --residual BEST.json (the policy's actions are
# corrections to an open-loop CMA-ES drive, agents/residual.py). RL Baselines3 Zoo format.
# The project's PPO file with a smaller initial exploration: log_std_init -1 (std 0.37 of
# the force bound instead of 1), so that early rollouts stay near the drive being corrected.
# Entries are keyed by env id: PeristalticPump-v1 and GearPump-v1, and their deprecated v0
# ids (the same environments) with the same values (YAML aliases), so that a command or an
# rl_zoo3 run of a v0 id still finds its entry.
PeristalticPump-v1: &peristaltic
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
GearPump-v1: &gear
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
PeristalticPump-v0: *peristaltic
GearPump-v0: *gear
