# `rts ablate`: the paper's ablation studies (AblateConfig in rts_torchrl/deploy/config.py:
# the deployment settings plus study / variant / seeds / name / cached_only), e.g.
#   rts ablate study=[component] seeds=[10000,20000] episodes=40 env.shift={layout:0.1}
defaults:
  - _schema_ablate
  - sampler: prior_guided_flow
  - memory: default
  - _self_
