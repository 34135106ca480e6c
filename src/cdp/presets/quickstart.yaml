# cdp preset 'quickstart': by benchmark suite and observation type, never by task (the env comes from
# the dataset or --env). `cdp quickstart`: a small CDP on MetaWorld reach with state observations, minutes on a CPU.
# Keys: env, obs, policy, model (CDPConfig fields), train (TrainConfig fields), collect, eval.
env: metaworld/reach
obs: state
model:
  history: 8
  n_valid: 8
  n_redundant: 4
  chunk: 4
  d_model: 128
  n_layers: 4
  n_heads: 4
  cyclic_period: 32
  dropout: 0.0
  history_noise: 0.16666666666666666
train:
  steps: 3000
  batch_size: 64
  lr: 0.001
  warmup_steps: 100
  ema_max: 0.999
  checkpoint_every: 500
  log_every: 50
collect:
  episodes: 50
  max_steps: 100
eval:
  episodes: 20
  max_steps: 100
