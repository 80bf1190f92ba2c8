# PPO settings with gSDE, state-dependent exploration (RL Baselines3 Zoo format; for
# micropump train ppo --hyperparams THIS_FILE or rl_zoo3 -conf THIS_FILE).
# The project's PPO file (ppo.yml) plus gSDE: use_sde, a new noise matrix every 4 steps, and
# the initial std of ppo.yml (log_std_init 0). After 32,768 steps (3 seeds, docs/rl.md):
# case II 1.94 +- 0.05x the paper's drive (the CMA-ES drive: 2.04x; ppo.yml: 1.19x after
# 65,536), case V 1.69 +- 0.09x (ppo.yml 1.51x). RL Zoo's log_std_init -2 learned more slowly
# (1.47x and 1.25x; case II 2.05x after 65,536). The GearPump entry is untried.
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
  use_sde: true
  sde_sample_freq: 4
  policy_kwargs: "dict(net_arch=[64, 64], log_std_init=0)"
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
  use_sde: true
  sde_sample_freq: 4
  policy_kwargs: "dict(net_arch=[64, 64], log_std_init=0)"
PeristalticPump-v0: *peristaltic
GearPump-v0: *gear
