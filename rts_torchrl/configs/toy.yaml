# `rts toy`: base vs Retrieve-then-Steer on TorchRL's ToyVLAEnv (tracking mode), same seeds.
# Override anything from the command line, e.g. `rts toy episodes=100 sampler=direct_replay`.
defaults:
  - sampler: prior_guided_flow
  - _self_

episodes: 60          # episodes per arm (base, RtS)
seed: 0
action_dim: 2
chunk_size: 4         # H
decisions: 2          # decisions per episode (chunks executed open loop)
success_steps: 8      # consecutive in-tolerance steps for success (the whole episode)
success_tol: 0.2
train_steps: 250      # brief flow-matching training: a partially competent frozen policy
hidden: 64
num_steps: 10         # Euler steps of the base sampler
k: 10
gamma_sim: 0.999
s_scale: 0.001
tau: 0.05
t_min: 0.3
eta: 0.95
out_dir: outputs/toy
