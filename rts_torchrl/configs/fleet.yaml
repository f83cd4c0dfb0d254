# `rts fleet`: N robots deploy Retrieve-then-Steer at once on Ray, with one hosted success
# memory (FleetConfig in rts_torchrl/fleet/config.py: the deployment settings plus robots /
# scope / address / cpus / restarts / commit_timeout_s), e.g.
#   rts fleet robots=4 episodes=20 scope=fleet 'env.shift={layout: 0.1}'
defaults:
  - _schema_fleet
  - sampler: prior_guided_flow
  - memory: default
  - _self_
