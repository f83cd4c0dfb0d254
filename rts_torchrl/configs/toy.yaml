# `rts toy`: base vs Retrieve-then-Steer on TorchRL's ToyVLAEnv (ToyConfig in
# rts_torchrl/deploy/toy.py); this file only picks the sampler group, e.g.
#   rts toy episodes=100 sampler=output_interpolation sampler.lam=0.3
defaults:
  - _schema_toy
  - sampler: prior_guided_flow
  - _self_
