# cdp preset 'sim-pixels': by benchmark suite and observation type, never by task (the env comes from
# the dataset or --env). The paper's simulation table (Adroit, DexArt, MetaWorld) at the official code's model size;
# 3000 epochs of 10 demos x 200 steps at batch 64 is about 94k steps.
# Keys: env, obs, policy, model (CDPConfig fields), train (TrainConfig fields), collect, eval.
obs: pixels
model: {}
train:
  steps: 94000
