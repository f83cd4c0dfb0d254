# `rts train`: behaviour cloning of the reference policy on a demo dataset (`rts demos`).
# Override from the command line, e.g. `rts train data=demos/transfer_cube steps=500`.
data: demos/transfer_cube
out: checkpoints/transfer_cube_flow.pt
cameras: [top]
kind: flow            # flow | diffusion
chunk_size: 50
num_steps: 10
d_model: 128
num_layers: 2
channels: 32
steps: 3000
batch_size: 32
lr: 3.0e-4
weight_decay: 1.0e-4
max_episodes: null
max_minutes: 60.0
log_every: 50
save_every: 250
seed: 0
init_from: null      # continue from a checkpoint with the same architecture
eval_every: 0        # run the policy in the env every N steps (0 = never); seeds 10000..
eval_episodes: 10
eval_shift: none     # none | default (the task's default deployment shift)
eval_execute: 10     # chunk actions executed per decision
