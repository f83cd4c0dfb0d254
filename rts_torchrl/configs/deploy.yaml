# `rts deploy`: the frozen base vs Retrieve-then-Steer on the same seeded episodes.
# The settings and their defaults are the dataclasses of rts_torchrl/deploy/config.py
# (DeployConfig); this file only picks the config groups. Override anything, e.g.
#   rts deploy episodes=20 sampler=direct_replay env.shift=none memory=unverified memory.dir=mem
defaults:
  - _schema_deploy
  - sampler: prior_guided_flow
  - memory: default
  - _self_
