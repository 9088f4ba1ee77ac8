# rl-zoo style (see ppo.yml): RecurrentPPO of sb3-contrib.
# The stress test's recurrent attacker (experiments/stress/learned.py), on 32 sub-envs.
stress-test:
  policy: MlpLstmPolicy
  n_steps: 32
  batch_size: 256
  n_epochs: 4
  learning_rate: 0.0003
  gamma: 0.99
  gae_lambda: 0.95
  ent_coef: 0.01
  policy_kwargs: "dict(lstm_hidden_size=32, net_arch=[64])"
