# rl-zoo style: see ppo.yml.
DelayAttack-v0:
  n_envs: 4
  policy: MlpPolicy
  learning_rate: 0.0005
  buffer_size: 100000
  learning_starts: 1000
  batch_size: 64
  gamma: 0.99
  train_freq: 4
  target_update_interval: 1000
  exploration_fraction: 0.3
  exploration_final_eps: 0.02
  policy_kwargs: "dict(net_arch=[64, 64])"
  env_kwargs:
    horizon: 1000
    alarm_penalty: 10.0
