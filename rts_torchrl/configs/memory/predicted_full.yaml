# Predicted successful full trajectory: the learned critic decides, no peak truncation.
defaults:
  - default
estimator: critic
critic: checkpoints/transfer_cube_critic.pt
truncate: false
