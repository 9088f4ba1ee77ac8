# rl-zoo style: see ppo.yml.
DelayAttack-v0:
  n_envs: 8
  policy: MlpPolicy
  n_steps: 16
  learning_rate: 0.0007
  gamma: 0.99
  ent_coef: 0.01
  policy_kwargs: "dict(net_arch=[64, 64])"
  env_kwargs:
    horizon: 1000
    alarm_penalty: 10.0
