# cdp preset 'robofactory-state': by benchmark suite and observation type, never by task (the env comes from
# the dataset or --env). RoboFactory (the paper's appendix): images 64 x 64, clouds of 128 points, history noise 1/2,
# 300 epochs; also the single-arm ManiSkill stand-ins.
# Keys: env, obs, policy, model (CDPConfig fields), train (TrainConfig fields), collect, eval.
obs: state
model:
  history_noise: 0.5
train:
  steps: 20000
