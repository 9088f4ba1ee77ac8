# rl-zoo style: one entry per environment id; every key is a stable-baselines3 PPO argument, except
# n_envs (sub-environments of the native vector env) and env_kwargs (DelayAttack-v0 arguments).
DelayAttack-v0:
  n_envs: 8
  policy: MlpPolicy
  n_steps: 256
  batch_size: 256
  n_epochs: 4
  learning_rate: 0.0003
  gamma: 0.99
  gae_lambda: 0.95
  ent_coef: 0.01
  clip_range: 0.2
  policy_kwargs: "dict(net_arch=[64, 64])"
  env_kwargs:
    horizon: 1000
    alarm_penalty: 10.0
# The stress test's black-box and white-box PPO attackers (experiments/stress/learned.py), on 32 sub-envs of
# the attack env of each setting.
stress-test:
  policy: MlpPolicy
  n_steps: 64
  batch_size: 256
  n_epochs: 4
  learning_rate: 0.0003
  gamma: 0.99
  gae_lambda: 0.95
  ent_coef: 0.01
  policy_kwargs: "dict(net_arch=[64, 64])"
# The RL detector (agents/train_rl_detector.py) on 16 sub-envs of DelayDetect-v0.
DelayDetect-v0:
  policy: MlpPolicy
  n_steps: 256
  batch_size: 512
  n_epochs: 4
  learning_rate: 0.0003
  gamma: 0.99
  gae_lambda: 0.95
  ent_coef: 0.01
  clip_range: 0.2
  policy_kwargs: "dict(net_arch=[64, 64])"
