# `rts deploy`: the frozen base vs Retrieve-then-Steer on the same seeded episodes.
# Override anything from the command line, e.g.
#   rts deploy episodes=20 sampler=direct_replay env.shift=none memory=unverified
defaults:
  - sampler: prior_guided_flow
  - memory: default
  - _self_

checkpoint: checkpoints/transfer_cube_ee_flow.pt   # relative to the working dir or the repo
episodes: 60          # per arm; sized to finish both arms in < 10 min on 2 cores
seed: 10000           # env seed: layouts of every episode (disjoint from the demo seeds)
execute: 10           # chunk actions executed per decision
arms: [base, rts]
base_sampler: null    # null = the policy kind's base sampler (flow_euler / ddim)
env:
  task: transfer_cube
  action_mode: ee
  shift: default      # default | none | {layout: 0.3, camera: 0.1, ...}
  shift_seed: 0
  max_steps: 400
  num_envs: 1
  parallel: false     # ParallelEnv workers instead of SerialEnv when num_envs > 1
rts:
  k: 10
  tau: 0.05
  use_dtw: true
  kappa: 2.0
  t_min: 0.3
  alpha: 1.0
  beta: 0.05
  gamma: 2.0
  fixed_t0: null      # a constant t0 (the fixed-t0 ablation)
  gamma_sim: null     # null: calibrated online from the memory (calibrate_similarity)
  s_scale: null
  gate_quantile: 0.25
  recalibrate_every: 5
logger: csv           # csv | tensorboard | wandb | '' (TorchRL loggers)
video: false
progress: true
out_dir: outputs/deploy
