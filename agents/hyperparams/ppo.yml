# PPO settings of micropump train (RL Baselines3 Zoo format; also for
# python -m rl_zoo3.train --algo ppo --env ENV --gym-packages micropump_env -conf THIS_FILE).
# Starting values from the project's PPO runs (docs/agents.md), not yet searched.
# Entries are keyed by env id: PeristalticPump-v1 and GearPump-v1, and their deprecated v0
# ids (the same environments) with the same values (YAML aliases), so that a command or an
# rl_zoo3 run of a v0 id still finds its entry.
PeristalticPump-v1: &peristaltic
  n_envs: 16
  n_timesteps: !!float 2e5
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
  policy_kwargs: "dict(net_arch=[64, 64])"
GearPump-v1: &gear
  n_envs: 8
  n_timesteps: !!float 5e4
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
  policy_kwargs: "dict(net_arch=[64, 64])"
PeristalticPump-v0: *peristaltic
GearPump-v0: *gear
