"""Continuous deployment by hand: the shipped frozen policy, a success memory that persists,
the memory writer on the env, and a TorchRL Collector.

    python examples/deploy_with_collector.py --episodes 3 --memory /tmp/rts_memory

Run it twice with the same ``--memory``: the second run starts from the first run's entries.
``rts deploy`` does the same with both arms, logging, plots and online gate calibration.
"""

import argparse

import torch
from torchrl.collectors import Collector
from torchrl.envs import TransformedEnv

from rts_torchrl.envs import AlohaBimanualEnv, SuccessMemoryWriter, get_task
from rts_torchrl.memory import SuccessMemory
from rts_torchrl.modules import (
    ActionLayout,
    ChunkExecutionActor,
    OnlineSimilarityCalibration,
    RetrievalKeyEncoder,
    RetrieveThenSteerPolicy,
)
from rts_torchrl.policies import ReferenceVLA, parameter_hash

parser = argparse.ArgumentParser()
parser.add_argument("--episodes", type=int, default=3)
parser.add_argument("--memory", default=None, help="persist the memory here")
parser.add_argument("--max-steps", type=int, default=400)
args = parser.parse_args()

frozen = ReferenceVLA.load("checkpoints/transfer_cube_ee_flow.pt")
before = parameter_hash(frozen)
cfg = frozen.config
key_dim = RetrievalKeyEncoder.key_dim(frozen.token_shape)    # pooled tokens of its cameras
memory = SuccessMemory(key_dim, cfg.chunk_size, cfg.action_dim,
                       directory=args.memory)                 # oracle stage progress, eta 0.95
layout = ActionLayout(**get_task("transfer_cube").action_layout("ee"))  # rotations, grippers
rts = RetrieveThenSteerPolicy(frozen, memory, layout=layout, sampler="prior_guided_flow",
                              generator=torch.Generator().manual_seed(0))
gate = OnlineSimilarityCalibration(rts)                       # closed until 2 episodes are in
execute = 10                                                  # chunk actions per decision
env = TransformedEnv(
    AlohaBimanualEnv("transfer_cube", action_mode="ee", cameras=cfg.cameras,
                     actions_per_step=execute, max_steps=args.max_steps, shift={"layout": 0.3}),
    SuccessMemoryWriter(memory, task="transfer_cube", on_commit=gate),
)
env.set_seed(10_000)
collector = Collector(env, ChunkExecutionActor(rts, execute), frames_per_batch=1,
                      total_frames=-1, trust_policy=True, auto_register_policy_transforms=False)
episodes = 0
for batch in collector:
    if batch["next", "done"].any():
        episodes += 1
        print(f"episode {episodes}: success={bool(batch['next', 'success'].any())} "
              f"memory={len(memory)} entries, prior used={bool(batch['rts', 'has_prior'].any())}")
    if episodes == args.episodes:
        break
collector.shutdown()
assert parameter_hash(frozen) == before, "the frozen policy changed"
print(memory.stats())
