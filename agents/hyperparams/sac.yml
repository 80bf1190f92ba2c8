# SAC settings of micropump train (RL Baselines3 Zoo format; also for
# python -m rl_zoo3.train --algo sac --env ENV --gym-packages micropump_env -conf THIS_FILE).
# gSDE exploration (use_sde, state-dependent noise, small initial std) with the RL Zoo's
# PyBullet-style learning rate and tau; one gradient step per environment step
# (gradient_steps: -1 = as many as the batched envs collected in the step) after a
# random-action warm-up of two episodes per env. On case II this reached 1.68x the paper's
# drive after 32,768 steps (3 seeds) where SAC without gSDE (Gaussian noise, lr 3e-4,
# tau 0.005) reached 0.89x (docs/rl.md). The GearPump entry takes the same values untried.
# Entries are keyed by env id: PeristalticPump-v1 and GearPump-v1, and their deprecated v0
# ids (the same environments) with the same values (YAML aliases), so that a command or an
# rl_zoo3 run of a v0 id still finds its entry.
PeristalticPump-v1: &peristaltic
  n_envs: 8
  n_timesteps: !!float 32768
  policy: 'MlpPolicy'
  normalize: true
  learning_starts: 1024
  buffer_size: 100000
  batch_size: 256
  learning_rate: !!float 7.3e-4
  gamma: 0.99
  tau: 0.02
  train_freq: 1
  gradient_steps: -1
  use_sde: true
  policy_kwargs: "dict(log_std_init=-3, net_arch=[256, 256])"
GearPump-v1: &gear
  n_envs: 8
  n_timesteps: !!float 16384
  policy: 'MlpPolicy'
  normalize: true
  learning_starts: 1024
  buffer_size: 50000
  batch_size: 256
  learning_rate: !!float 7.3e-4
  gamma: 0.99
  tau: 0.02
  train_freq: 1
  gradient_steps: -1
  use_sde: true
  policy_kwargs: "dict(log_std_init=-3, net_arch=[256, 256])"
PeristalticPump-v0: *peristaltic
GearPump-v0: *gear
