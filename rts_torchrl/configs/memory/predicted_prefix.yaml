# Predicted successful prefix: the learned critic's score and peak (the paper's default).
defaults:
  - default
estimator: critic
critic: checkpoints/transfer_cube_critic.pt
