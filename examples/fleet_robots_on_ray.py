"""A fleet by hand: a memory host on Ray and robots whose memories are replicas of it.

    python examples/fleet_robots_on_ray.py --robots 2 --episodes 2 --memory /tmp/rts_fleet

Each robot is a Ray actor running the loop of ``deploy_with_collector.py`` with a
``FleetMemoryReplica`` as its memory: its verified episodes go to the host (written once,
persisted in ``--memory``), and every robot's next decisions retrieve from them. ``rts fleet``
does the same with restarts, per-robot results and plots.
"""

import argparse

import ray
import torch
from torchrl.collectors import Collector
from torchrl.envs import Compose, TransformedEnv

parser = argparse.ArgumentParser()
parser.add_argument("--robots", type=int, default=2)
parser.add_argument("--episodes", type=int, default=2)
parser.add_argument("--memory", required=True, help="the host persists the memory here")
parser.add_argument("--max-steps", type=int, default=400)
args = parser.parse_args()

CHECKPOINT = "checkpoints/transfer_cube_ee_flow.pt"


@ray.remote(num_cpus=0)
class Robot:
    def __init__(self, name: str, host) -> None:
        self.name, self.host = name, host

    def run(self, episodes: int, seed: int, max_steps: int) -> list[str]:
        from rts_torchrl.envs import AlohaBimanualEnv, SuccessMemoryWriter, get_task
        from rts_torchrl.fleet import FleetMemoryReplica, FleetMemorySync
        from rts_torchrl.modules import (
            ActionLayout,
            ChunkExecutionActor,
            OnlineSimilarityCalibration,
            RetrieveThenSteerPolicy,
        )
        from rts_torchrl.policies import ReferenceVLA

        torch.set_num_threads(1)
        frozen = ReferenceVLA.load(CHECKPOINT)
        cfg = frozen.config
        from rts_torchrl.modules import RetrievalKeyEncoder

        key_dim = RetrievalKeyEncoder.key_dim(frozen.token_shape)
        memory = FleetMemoryReplica(self.host, key_dim, cfg.chunk_size, cfg.action_dim,
                                    source=self.name)  # a local copy of the host's memory
        layout = ActionLayout(**get_task("transfer_cube").action_layout("ee"))
        rts = RetrieveThenSteerPolicy(frozen, memory, layout=layout,
                                      generator=torch.Generator().manual_seed(seed))
        gate = OnlineSimilarityCalibration(rts)  # calibrated on the fleet's entries
        env = TransformedEnv(
            AlohaBimanualEnv("transfer_cube", action_mode="ee", cameras=cfg.cameras,
                             actions_per_step=10, max_steps=max_steps, shift={"layout": 0.1}),
            Compose(SuccessMemoryWriter(memory, task="transfer_cube", on_commit=gate),  # to the host
                    FleetMemorySync(memory)))  # applies the fleet's commits between decisions
        env.set_seed(seed)
        collector = Collector(env, ChunkExecutionActor(rts, 10), frames_per_batch=1,
                              total_frames=-1, trust_policy=True,
                              auto_register_policy_transforms=False)
        lines = []
        for batch in collector:
            if batch["next", "done"].any():
                lines.append(f"{self.name} episode {len(lines) + 1}: success="
                             f"{bool(batch['next', 'success'].any())}, fleet memory "
                             f"{len(memory)} entries")
            if len(lines) == episodes:
                break
        collector.shutdown()
        memory.close()  # waits for the host's last acknowledgement
        return lines


ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
from rts_torchrl.fleet.run import start_host  # noqa: E402
from rts_torchrl.modules import RetrievalKeyEncoder  # noqa: E402
from rts_torchrl.policies import ReferenceVLA  # noqa: E402

frozen = ReferenceVLA.load(CHECKPOINT)
host = start_host(args.memory, RetrievalKeyEncoder.key_dim(frozen.token_shape),
                  frozen.chunk_size, frozen.action_dim)
robots = [Robot.remote(f"robot-{r}", host) for r in range(args.robots)]
for lines in ray.get([robot.run.remote(args.episodes, 10_000 + 1000 * r, args.max_steps)
                      for r, robot in enumerate(robots)]):
    print("\n".join(lines))
print({name: stats["size"] for name, stats in ray.get(host.stats.remote()).items()})
ray.get(host.close.remote())
ray.shutdown()
