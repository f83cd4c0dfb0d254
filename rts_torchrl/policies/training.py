"""Behaviour cloning of the reference policy on a demonstration dataset (``rts train``).

Periodic evaluation in the environment is injected (``train_reference_policy(cfg,
evaluate=...)``): this module never imports the deployment code that runs episodes.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers import RandomSampler
from torchrl.envs.transforms import ActionChunkTransform

from rts_torchrl._io import atomic_write_json
from rts_torchrl.policies.base import freeze
from rts_torchrl.policies.reference import ReferenceVLA, ReferenceVLAConfig

__all__ = ["TrainConfig", "build_training_buffer", "train_reference_policy"]

_EVAL_SHIFTS = ("none", "nominal", "default")


@dataclass
class TrainConfig:
    """``rts train``: settings of :func:`train_reference_policy`.

    ``__post_init__`` raises a ``ValueError`` naming a bad field (``cameras`` also takes
    ``"top,left_wrist"``).

    Examples:
        >>> TrainConfig(cameras="top,left_wrist").cameras
        ['top', 'left_wrist']
        >>> TrainConfig(eval_shift="fog")
        Traceback (most recent call last):
        ...
        ValueError: TrainConfig.eval_shift must be one of ['none', 'nominal', 'default'], got 'fog'.
    """

    data: str = "demos/transfer_cube"
    out: str = "checkpoints/transfer_cube_flow.pt"
    cameras: list[str] = field(default_factory=lambda: ["top"])
    kind: str = "flow"
    chunk_size: int = 50
    num_steps: int = 10
    #: diffusion noise schedule (``ReferenceVLAConfig.beta_schedule``)
    beta_schedule: str = "linear"
    d_model: int = 128
    num_layers: int = 2
    channels: int = 32
    steps: int = 3000
    batch_size: int = 32
    lr: float = 3e-4
    weight_decay: float = 1e-4
    max_episodes: int | None = None
    max_minutes: float = 60.0
    log_every: int = 50
    save_every: int = 250
    seed: int = 0
    #: continue from this checkpoint's weights (same architecture; its ``kind``,
    #: ``num_steps``, ``beta_schedule`` and, as many, ``instructions`` may differ: a diffusion
    #: policy can start from a flow policy's weights, an insertion policy from a transfer-cube
    #: one; the noise schedule buffer is the new configuration's)
    init_from: str | None = None
    eval_every: int = 0  #: run the policy in the env every this many steps (0 = never)
    eval_episodes: int = 10  #: episodes per periodic evaluation (seeds 10000.., not demo seeds)
    eval_shift: str = "none"  #: "none" or "default" (the task's default deployment shift)
    eval_execute: int = 10  #: chunk actions executed per decision during evaluation

    def __post_init__(self) -> None:
        owner = "TrainConfig"
        for name in ("data", "out"):
            if not str(getattr(self, name)):
                raise ValueError(f"{owner}.{name} must name a path, got ''.")
        if isinstance(self.cameras, str):
            self.cameras = [c.strip() for c in self.cameras.split(",") if c.strip()]
        self.cameras = list(self.cameras)
        if not self.cameras or len(set(self.cameras)) != len(self.cameras):
            raise ValueError(f"{owner}.cameras must name distinct cameras, got {self.cameras!r}.")
        if self.kind not in ("flow", "diffusion"):
            raise ValueError(f"{owner}.kind must be 'flow' or 'diffusion', got {self.kind!r}.")
        minimum = {"chunk_size": 1, "num_steps": 1, "d_model": 1, "num_layers": 1, "channels": 1,
                   "steps": 0, "batch_size": 1, "log_every": 1, "save_every": 1, "eval_every": 0,
                   "eval_episodes": 1, "eval_execute": 1}
        for name, low in minimum.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"{owner}.{name} must be an integer >= {low}, got {value!r}.")
        if not float(self.lr) > 0.0:
            raise ValueError(f"{owner}.lr must be > 0, got {self.lr!r}.")
        if float(self.weight_decay) < 0.0:
            raise ValueError(f"{owner}.weight_decay must be >= 0, got {self.weight_decay!r}.")
        if not float(self.max_minutes) > 0.0:
            raise ValueError(f"{owner}.max_minutes must be > 0, got {self.max_minutes!r}.")
        if self.max_episodes is not None and int(self.max_episodes) < 1:
            raise ValueError(f"{owner}.max_episodes must be None or >= 1, got {self.max_episodes!r}.")
        if str(self.eval_shift).strip().lower() not in _EVAL_SHIFTS:
            raise ValueError(f"{owner}.eval_shift must be one of {list(_EVAL_SHIFTS)}, got {self.eval_shift!r}.")


def build_training_buffer(dataset, cfg: TrainConfig) -> tuple[TensorDictReplayBuffer, dict]:
    """Chunk targets per episode (TorchRL ``ActionChunkTransform``) in a replay buffer.

    Returns the buffer and the normalisation statistics of actions and states.
    """
    chunker = ActionChunkTransform(chunk_size=cfg.chunk_size)
    episodes = range(dataset.num_episodes if cfg.max_episodes is None
                     else min(cfg.max_episodes, dataset.num_episodes))
    rows = []
    for i in episodes:
        ep = dataset.episode(i)
        window = TensorDict({"action": ep["action"].unsqueeze(0)}, batch_size=[1, ep.shape[0]])
        window = chunker(window)
        rows.append(TensorDict(
            {
                "observation": {
                    "image": TensorDict({c: ep["observation", "image", c].as_tensor()
                                         if hasattr(ep["observation", "image", c], "as_tensor")
                                         else ep["observation", "image", c] for c in cfg.cameras},
                                        batch_size=ep.shape),
                    "state": ep["observation", "state"],
                },
                "chunk": window["vla_action", "chunk"][0],
                "pad": window["action_is_pad"][0],
            },
            batch_size=ep.shape,
        ).clone())
    data = torch.cat(rows, 0)
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(data.shape[0]), sampler=RandomSampler(), batch_size=cfg.batch_size
    )
    buffer.extend(data)
    actions = torch.cat([dataset.episode(i)["action"] for i in episodes]).float()
    states = data["observation", "state"].float()
    stats = {"action_mean": actions.mean(0), "action_std": actions.std(0),
             "state_mean": states.mean(0), "state_std": states.std(0)}
    return buffer, stats


def train_reference_policy(
    cfg: TrainConfig,
    *,
    evaluate: Callable[..., dict[str, Any]] | None = None,
    progress: bool = True,
) -> dict:
    """Trains a :class:`ReferenceVLA` on ``cfg.data`` and saves it to ``cfg.out``.

    Every ``cfg.eval_every`` steps (and after the last one) the policy is evaluated in the
    environment by the injected ``evaluate`` callable, on a frozen deep copy (training goes
    on bit for bit as without evaluation)::

        evaluate(policy, *, task, action_mode, episodes, execute, shift) -> dict

    with the dataset's task and action mode, ``cfg.eval_episodes``, ``cfg.eval_execute`` and
    ``cfg.eval_shift`` resolved by :func:`~rts_torchrl.envs.resolve_shift` (``None`` or a
    ``{name: magnitude}`` mapping). The numbers it returns (e.g. ``success_rate``,
    ``mean_max_stage``) are logged under ``"evaluations"``, with ``step`` and ``minutes``.

    Args:
        cfg (TrainConfig): the settings.

    Keyword Args:
        evaluate (callable, optional): the evaluation; required when ``cfg.eval_every > 0``.
        progress (bool, optional): show a tqdm bar. Defaults to ``True``.

    Returns:
        the summary written beside the checkpoint (``cfg.out`` with ``.json``).
    """
    from tqdm import tqdm

    from rts_torchrl.envs.demos import DemoDataset
    from rts_torchrl.envs.shifts import resolve_shift

    if not isinstance(cfg, TrainConfig):
        raise TypeError(f"train_reference_policy: expected a TrainConfig, got {type(cfg).__name__}.")
    if cfg.eval_every and evaluate is None:
        raise ValueError(
            f"train_reference_policy: TrainConfig.eval_every={cfg.eval_every} needs an evaluate "
            "callable (evaluate(policy, *, task, action_mode, episodes, execute, shift) -> dict); "
            "pass evaluate=... or set eval_every=0."
        )

    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    dataset = DemoDataset(cfg.data)
    missing = [c for c in cfg.cameras if c not in dataset.manifest["cameras"]]
    if missing:
        raise ValueError(
            f"train_reference_policy: TrainConfig.cameras {missing} are not in the dataset (it has {dataset.manifest['cameras']})."
        )
    buffer, stats = build_training_buffer(dataset, cfg)
    h, w = dataset.manifest["image_size"]
    config = ReferenceVLAConfig(
        cameras=tuple(cfg.cameras), image_size=(h, w), state_dim=14, action_dim=14,
        chunk_size=cfg.chunk_size, kind=cfg.kind, num_steps=cfg.num_steps,
        beta_schedule=cfg.beta_schedule, channels=cfg.channels,
        d_model=cfg.d_model, num_layers=cfg.num_layers,
        instructions=(dataset.manifest["instruction"],),
    )
    policy = ReferenceVLA(config)
    policy.set_normalization(**stats)
    if cfg.init_from is not None:
        start_from = ReferenceVLA.load(cfg.init_from)
        same_architecture = dataclasses.replace(
            start_from.config, kind=config.kind, num_steps=config.num_steps,
            beta_schedule=config.beta_schedule,
            # another task's instructions, as many: the embedding rows carry over
            instructions=(config.instructions if len(config.instructions)
                          == len(start_from.config.instructions) else start_from.config.instructions))
        if same_architecture != config:
            raise ValueError(
                f"train_reference_policy: TrainConfig.init_from={cfg.init_from} has configuration {start_from.config}, "
                f"which differs from the requested {config}."
            )
        state = start_from.state_dict()
        state["_alphas_cumprod"] = policy.alphas_cumprod.clone()  # the schedule trained here
        policy.load_state_dict(state)
        # the weights carry over, the normalization is this dataset's (another task's actions
        # normalized by the old task's statistics can sit hundreds of sigma out)
        policy.set_normalization(**stats)
    opt = torch.optim.AdamW(policy.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    warmup = max(1, min(100, cfg.steps // 10))
    sched = torch.optim.lr_scheduler.LambdaLR(  # linear warm-up, then cosine decay
        opt, lambda s: min(1.0, (s + 1) / warmup) * 0.5 * (1 + math.cos(math.pi * min(s, cfg.steps) / max(1, cfg.steps)))
    )
    out = Path(cfg.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    task = dataset.manifest["task"]
    eval_kwargs = {"task": task, "action_mode": dataset.manifest["action_mode"],
                   "episodes": cfg.eval_episodes, "execute": cfg.eval_execute,
                   "shift": resolve_shift(task, cfg.eval_shift) if cfg.eval_every else None}
    evals = []

    def run_evaluation(step: int) -> None:
        # a frozen copy: RtS freezes the policy it runs, the trained one must stay trainable
        result = evaluate(freeze(copy.deepcopy(policy)), **eval_kwargs)
        numbers = {k: v for k, v in result.items() if isinstance(v, (bool, int, float, str))}
        evals.append({**numbers, "step": step, "minutes": (time.time() - start) / 60})
        if "success_rate" in result:
            bar.write(f"step {step}: success {result['success_rate']:.2f} over {cfg.eval_episodes} "
                      f"episodes (mean max stage {result.get('mean_max_stage', float('nan')):.2f})")

    log = []
    start = time.time()
    bar = tqdm(range(cfg.steps), disable=not progress, desc="train")
    ema = None
    done = 0
    for step in bar:
        batch = buffer.sample()
        loss = policy.loss(batch, batch["chunk"], batch["pad"], generator=gen)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
        opt.step()
        sched.step()
        done = step + 1
        value = loss.item()
        ema = value if ema is None else 0.98 * ema + 0.02 * value
        if step % cfg.log_every == 0:
            log.append({"step": step, "loss": value, "loss_ema": ema, "minutes": (time.time() - start) / 60})
            bar.set_postfix(loss=f"{ema:.4f}")
        elapsed = (time.time() - start) / 60
        if step % cfg.save_every == 0 or elapsed > cfg.max_minutes:
            policy.save(out, extra={"train": asdict(cfg), "step": step, "minutes": elapsed, "log": log})
        if cfg.eval_every and done % cfg.eval_every == 0:
            run_evaluation(done)
        if elapsed > cfg.max_minutes:
            break
    if cfg.eval_every and (not evals or evals[-1]["step"] != done):
        run_evaluation(done)
    minutes = (time.time() - start) / 60
    policy.save(out, extra={"train": asdict(cfg), "step": done, "minutes": minutes, "log": log,
                            "evaluations": evals})
    summary = {"checkpoint": str(out), "steps": done, "minutes": minutes,
               "final_loss_ema": ema, "samples": len(buffer), "log": log, "evaluations": evals}
    atomic_write_json(out.with_suffix(".json"), summary)
    return summary
