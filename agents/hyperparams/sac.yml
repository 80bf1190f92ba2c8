# SAC settings of micropump train (RL Baselines3 Zoo format; also for
# python -m rl_zoo3.train --algo sac --env ENV --gym-packages micropump_env -conf THIS_FILE).
# One gradient step per environment step (gradient_steps: -1 = as many as the batched envs
# collected in the step), after a random-action warm-up of two episodes per env.
PeristalticPump-v0:
  n_envs: 8
  n_timesteps: !!float 5e4
  policy: 'MlpPolicy'
  normalize: true
  learning_starts: 1024
  buffer_size: 100000
  batch_size: 256
  learning_rate: !!float 3e-4
  gamma: 0.99
  tau: 0.005
  train_freq: 1
  gradient_steps: -1
  policy_kwargs: "dict(net_arch=[256, 256])"
GearPump-v0:
  n_envs: 8
  n_timesteps: !!float 2e4
  policy: 'MlpPolicy'
  normalize: true
  learning_starts: 1024
  buffer_size: 50000
  batch_size: 256
  learning_rate: !!float 3e-4
  gamma: 0.99
  tau: 0.005
  train_freq: 1
  gradient_steps: -1
  policy_kwargs: "dict(net_arch=[256, 256])"
