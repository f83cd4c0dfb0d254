"""Training the pairwise progress critic on demonstration frames (``rts train-critic``).

Pairs are drawn from the successful episodes of a :class:`~rts_torchrl.envs.DemoDataset`
and labelled with :func:`~rts_torchrl.functional.vlac_pair_labels`: for an episode whose
frames are ``0 .. T`` (the last stored frame, one control step before the success is
registered, stands for completion), the forward pair ``(o_i, o_j)`` gets
:math:`c = 100 (j - i) / (T - i)` and the reversed pair its negative. The failure-like
supervision VLAC uses and that a success-only dataset allows is here: reversed pairs
(regression, negative labels; the critic is antisymmetric, so they are also enforced by
construction) and static pairs (one frame against an independently augmented copy of
itself: label ``0``). Demonstration frames never stand still in the scripted demos (no
two consecutive frames have the same robot state), so there is no static segment to
relabel.

Optionally (``failures=DIR``), scripted failure episodes
(:func:`~rts_torchrl.critic.data.record_failure_demos`: a missed grasp or a
dropped cube) join the batches with probability ``failure_fraction``; their frames carry
the progress of :func:`~rts_torchrl.critic.data.failure_progress` (it stops rising
once the episode has left the successful path) and their pairs the labels of
:func:`~rts_torchrl.critic.data.progress_pair_labels`. Without them, a critic
trained on successes only follows the arms and accepts empty-handed handovers
(``docs/critic.md``).

Gap distribution (control steps): with probability ``end_fraction`` a pair of a successful
episode ends at the completion frame (label ``100``); otherwise the gap is uniform in
``[1, near_gap]`` (deployment evaluates every ``Delta`` decisions of ``execute`` control
steps each), or, with probability ``far_fraction``, uniform over the whole episode.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor
from torch.nn import functional as F

from rts_torchrl._io import atomic_write_json
from rts_torchrl.critic.data import T_CLOSE, T_REF, failure_progress, progress_pair_labels
from rts_torchrl.critic.model import PairwiseProgressCritic, PairwiseProgressCriticConfig
from rts_torchrl.critic.progress import CriticProgress
from rts_torchrl.functional import vlac_pair_labels

__all__ = [
    "TrainCriticConfig",
    "DemoFrames",
    "sample_pairs",
    "critic_loss",
    "demo_calibration",
    "train_progress_critic",
]


@dataclass
class TrainCriticConfig:
    """``rts train-critic``: settings of :func:`train_progress_critic`.

    ``__post_init__`` raises a ``ValueError`` naming a bad field; ``failures`` and
    ``cameras`` also take comma-separated strings.

    Examples:
        >>> TrainCriticConfig(cameras="top,left_wrist", failures="a,b").failures
        ['a', 'b']
        >>> TrainCriticConfig(steps=0)
        Traceback (most recent call last):
        ...
        ValueError: TrainCriticConfig.steps must be >= 1, got 0.
    """

    data: str = "demos/transfer_cube_ee"
    #: optional datasets of scripted failures (record_failure_demos), a list or "DIR,DIR"
    failures: list[str] = field(default_factory=list)
    failure_fraction: float = 0.35  #: share of pairs drawn from failure episodes (if any)
    val_failures: int = 4  #: the last failure episodes of each failure dataset, held out
    out: str = "checkpoints/transfer_cube_critic.pt"
    cameras: list[str] = field(default_factory=lambda: ["top", "left_wrist", "right_wrist"])
    downsample: list[int] = field(default_factory=lambda: [1, 2, 2])  #: per camera; [] = 1 each
    channels: int = 32
    feature_dim: int = 64
    hidden_dim: int = 256
    steps: int = 3000
    batch_size: int = 32
    lr: float = 1e-3
    weight_decay: float = 1e-4
    max_minutes: float = 15.0
    near_gap: int = 40
    far_fraction: float = 0.3
    end_fraction: float = 0.15
    static_fraction: float = 0.1
    reverse_fraction: float = 0.5
    shift_pixels: int = 3
    val_episodes: int = 5  #: the last episodes of the dataset, held out for validation
    max_episodes: int | None = None
    eval_every: int = 10  #: control steps between frames in the held-out demo calibration
    log_every: int = 50
    save_every: int = 500
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("data", "out"):
            if not str(getattr(self, name)):
                raise ValueError(f"TrainCriticConfig.{name} must name a path, got ''.")
        for name in ("steps", "batch_size", "near_gap", "log_every", "save_every", "eval_every",
                     "channels", "feature_dim", "hidden_dim"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"TrainCriticConfig.{name} must be >= 1, got {getattr(self, name)!r}.")
        for name in ("far_fraction", "end_fraction", "static_fraction", "reverse_fraction",
                     "failure_fraction"):
            if not 0.0 <= float(getattr(self, name)) <= 1.0:
                raise ValueError(f"TrainCriticConfig.{name} must be in [0, 1], got {getattr(self, name)!r}.")
        if self.end_fraction + self.static_fraction > 1.0:
            raise ValueError("TrainCriticConfig: end_fraction + static_fraction must be <= 1.")
        if self.val_episodes < 0 or self.val_failures < 0 or self.shift_pixels < 0:
            raise ValueError("TrainCriticConfig: val_episodes, val_failures and shift_pixels must be >= 0.")
        if not float(self.lr) > 0.0 or float(self.weight_decay) < 0.0:
            raise ValueError(
                f"TrainCriticConfig.lr must be > 0 and weight_decay >= 0, got lr={self.lr!r}, "
                f"weight_decay={self.weight_decay!r}."
            )
        if self.max_episodes is not None and int(self.max_episodes) < 1:
            raise ValueError(f"TrainCriticConfig.max_episodes must be None or >= 1, got {self.max_episodes!r}.")
        if self.failures is None:
            self.failures = []
        if isinstance(self.failures, str):
            self.failures = [f for f in self.failures.split(",") if f]
        self.failures = list(self.failures)
        if isinstance(self.cameras, str):
            self.cameras = [c for c in self.cameras.split(",") if c]
        self.cameras = list(self.cameras)
        if not self.cameras:
            raise ValueError("TrainCriticConfig.cameras must name at least one camera, got [].")
        if isinstance(self.downsample, str):
            self.downsample = [d for d in self.downsample.split(",") if d.strip()]
        try:
            self.downsample = [int(d) for d in self.downsample]
        except (TypeError, ValueError):
            raise ValueError(
                f"TrainCriticConfig.downsample must be integers (one per camera), got {self.downsample!r}."
            ) from None


class DemoFrames:
    """Frames of some episodes, in RAM (uint8), with their progress, for pair sampling.

    Args:
        frames (dict): ``{camera: uint8 [N, 3, H, W]}``, episodes back to back.
        lengths (sequence of int): number of frames of each episode.
        success (sequence of bool, optional): whether each episode succeeds (its last frame
            completes the task). Defaults to all ``True``.
        progress (Tensor, optional): ``[N]`` per-frame progress in ``[0, 1]``, used for the
            labels of failed episodes. Defaults to ``t / (length - 1)`` in every episode.
    """

    def __init__(self, frames: dict[str, Tensor], lengths, success=None, progress=None) -> None:
        self.frames = frames
        self.lengths = torch.as_tensor(list(lengths), dtype=torch.int64)
        if (self.lengths < 2).any():
            raise ValueError("DemoFrames: every episode needs at least 2 frames.")
        self.starts = torch.cat([torch.zeros(1, dtype=torch.int64), self.lengths.cumsum(0)[:-1]])
        n = int(self.lengths.sum())
        for cam, f in frames.items():
            if f.shape[0] != n:
                raise ValueError(f"DemoFrames: camera {cam!r} holds {f.shape[0]} frames, lengths sum to {n}.")
        self.success = (torch.ones(len(self.lengths), dtype=torch.bool) if success is None
                        else torch.as_tensor(list(success), dtype=torch.bool))
        if progress is None:
            progress = torch.cat([torch.arange(int(n_)) / (int(n_) - 1) for n_ in self.lengths])
        self.progress = torch.as_tensor(progress, dtype=torch.float32)
        if self.progress.shape != (n,) or self.success.shape != self.lengths.shape:
            raise ValueError("DemoFrames: progress must be [N] and success [num_episodes].")

    @classmethod
    def from_dataset(cls, dataset, cameras, episodes) -> DemoFrames:
        """Reads ``episodes`` of a :class:`~rts_torchrl.envs.DemoDataset`; a failed episode
        needs its fault in the manifest's ``failure_plans`` (scripted failures)."""
        episodes = list(episodes)
        infos = [dataset.manifest["episodes"][i] for i in episodes]
        plans = dataset.manifest.get("failure_plans", {})
        progress = []
        for info in infos:
            if info["success"]:
                progress.append(torch.arange(info["length"]) / (info["length"] - 1))
            elif str(info["seed"]) in plans:
                progress.append(failure_progress(
                    plans[str(info["seed"])], info["length"],
                    t_ref=dataset.manifest.get("t_ref", T_REF), t_close=dataset.manifest.get("t_close", T_CLOSE)))
            else:
                raise ValueError(
                    f"DemoFrames: episode with seed {info['seed']} of {dataset.path} failed and has no "
                    "failure plan; the critic trains on successes and on scripted failures "
                    "(record_failure_demos)."
                )
        frames = {}
        for cam in cameras:
            column = dataset.steps["observation", "image", cam]
            frames[cam] = torch.cat([
                torch.as_tensor(column[i["start"] : i["start"] + i["length"]]).clone() for i in infos
            ])
        return cls(frames, [i["length"] for i in infos], [i["success"] for i in infos],
                   torch.cat(progress) if progress else None)

    @staticmethod
    def concat(parts: list[DemoFrames]) -> DemoFrames:
        parts = [p for p in parts if p is not None]
        cams = list(parts[0].frames)
        return DemoFrames({c: torch.cat([p.frames[c] for p in parts]) for c in cams},
                          torch.cat([p.lengths for p in parts]).tolist(),
                          torch.cat([p.success for p in parts]).tolist(),
                          torch.cat([p.progress for p in parts]))

    @property
    def num_episodes(self) -> int:
        return self.lengths.numel()

    def gather(self, index: Tensor) -> dict[str, Tensor]:
        return {c: f[index] for c, f in self.frames.items()}


def sample_pairs(
    demos: DemoFrames, batch: int, cfg: TrainCriticConfig, generator: torch.Generator
) -> dict[str, Tensor]:
    """Draws ``batch`` labelled pairs: global frame indices ``first`` / ``second``, ``label``
    (``[-100, 100]``), ``static`` (a frame against itself, augmented independently) and
    ``failure`` (drawn from a failed episode, with probability ``cfg.failure_fraction`` when
    ``demos`` holds any)."""
    g = generator
    succ = torch.nonzero(demos.success).flatten()
    fail = torch.nonzero(~demos.success).flatten()
    from_fail = torch.rand(batch, generator=g) < (cfg.failure_fraction if fail.numel() else 0.0)
    if not succ.numel():
        from_fail = torch.ones(batch, dtype=torch.bool)
    pick_s = succ[torch.randint(0, max(1, succ.numel()), (batch,), generator=g)] if succ.numel() else fail[:1].expand(batch)
    pick_f = fail[torch.randint(0, max(1, fail.numel()), (batch,), generator=g)] if fail.numel() else pick_s
    ep = torch.where(from_fail, pick_f, pick_s)
    last = demos.lengths[ep] - 1  # index T of the last frame (completion, for a success)
    u = torch.rand(batch, generator=g)
    end = (u < cfg.end_fraction) & ~from_fail
    static = (u >= cfg.end_fraction) & (u < cfg.end_fraction + cfg.static_fraction)
    far = torch.rand(batch, generator=g) < cfg.far_fraction
    span = torch.where(far, last, torch.clamp(last, max=cfg.near_gap))
    gap = 1 + (torch.rand(batch, generator=g) * span).long().clamp(max=last - 1)
    a = (torch.rand(batch, generator=g) * (last - gap + 1)).long().clamp(max=last - gap)
    b = a + gap
    a = torch.where(end, last - gap, a)
    b = torch.where(end, last, b)
    b = torch.where(static, a, b)
    reverse = (torch.rand(batch, generator=g) < cfg.reverse_fraction) & ~static
    first, second = torch.where(reverse, b, a), torch.where(reverse, a, b)
    base = demos.starts[ep]
    label = torch.where(
        from_fail,
        progress_pair_labels(demos.progress[base + first], demos.progress[base + second]),
        vlac_pair_labels(first, second, last).float(),
    )
    label = torch.where(static, torch.zeros_like(label), label)
    return {"first": base + first, "second": base + second, "label": label, "static": static,
            "failure": from_fail}


def _shift(images: Tensor, pixels: int, generator: torch.Generator) -> Tensor:
    """Random translation by up to ``pixels`` per sample (replicate padding)."""
    if pixels == 0:
        return images
    n, _, h, w = images.shape
    padded = F.pad(images, (pixels,) * 4, mode="replicate")
    dx = torch.randint(0, 2 * pixels + 1, (n,), generator=generator).tolist()
    dy = torch.randint(0, 2 * pixels + 1, (n,), generator=generator).tolist()
    return torch.stack([padded[i, :, dy[i] : dy[i] + h, dx[i] : dx[i] + w] for i in range(n)])


def _batch_views(demos: DemoFrames, index: Tensor, pixels: int, generator) -> dict[str, Tensor]:
    return {c: _shift(v.float() / 255.0, pixels, generator) for c, v in demos.gather(index).items()}


def critic_loss(critic: PairwiseProgressCritic, demos: DemoFrames, pairs: dict[str, Tensor],
                pixels: int, generator: torch.Generator | None) -> Tensor:
    """Mean squared error of ``c / 100`` against the labels (both on the ``[-1, 1]`` scale)."""
    first = _batch_views(demos, pairs["first"], pixels, generator)
    second = _batch_views(demos, pairs["second"], pixels, generator)
    pred = critic(first, second)
    return F.mse_loss(pred / 100.0, pairs["label"] / 100.0)


def demo_calibration(critic: PairwiseProgressCritic, demos: DemoFrames, every: int,
                     eta: float = 0.95) -> dict[str, Any]:
    """Completion scores of whole demo episodes with frames every ``every`` control steps."""
    from rts_torchrl.memory import calibrate_episode

    estimator = CriticProgress(critic)
    scores = []
    was_training = critic.training
    for e in range(demos.num_episodes):
        start, length = int(demos.starts[e]), int(demos.lengths[e])
        idx = list(range(0, length, every))
        if idx[-1] != length - 1:
            idx.append(length - 1)
        frames = demos.gather(torch.tensor(idx) + start)
        cal = calibrate_episode(frames[critic.config.cameras[0]] if len(frames) == 1 else
                                [{c: v[i] for c, v in frames.items()} for i in range(len(idx))],
                                len(idx) - 1, estimator=estimator, interval=1, eta=eta)
        scores.append(cal.score)
    critic.train(was_training).requires_grad_(True)
    success = demos.success.tolist()
    accepted = [s >= eta - 1e-9 for s in scores]
    return {"scores": scores, "success": success,
            "accepted": sum(a for a, s in zip(accepted, success) if s),
            "episodes": sum(success),
            "failures_accepted": sum(a for a, s in zip(accepted, success) if not s),
            "failures": len(success) - sum(success)}


def train_progress_critic(cfg: TrainCriticConfig | None = None, *, progress: bool = True,
                          **overrides) -> dict[str, Any]:
    """Trains a :class:`~rts_torchrl.critic.PairwiseProgressCritic` on ``cfg.data``.

    Episodes ``0 .. E - val_episodes - 1`` train, the last ``val_episodes`` validate (loss on
    a fixed set of pairs, and the completion score of each whole held-out episode); the same
    with ``val_failures`` for the failed episodes of ``cfg.failures``, if given. Training
    stops at ``cfg.steps`` or after ``cfg.max_minutes``; the learning rate follows a linear
    warm-up and a cosine decay over whichever of the two budgets is nearer its end. The
    checkpoint (and a ``.json`` summary beside it) is written to ``cfg.out``.

    Args:
        cfg (TrainCriticConfig, optional): settings; keyword ``overrides`` replace fields.

    Keyword Args:
        progress (bool, optional): show a tqdm bar. Defaults to ``True``.

    Returns:
        the summary written beside the checkpoint.
    """
    from tqdm import tqdm

    from rts_torchrl.envs.demos import DemoDataset

    cfg = TrainCriticConfig(**{**(asdict(cfg) if cfg is not None else {}), **overrides})
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    dataset = DemoDataset(cfg.data)
    missing = [c for c in cfg.cameras if c not in dataset.manifest["cameras"]]
    if missing:
        raise ValueError(
            f"train_progress_critic: cameras {missing} are not in {cfg.data} (it has "
            f"{dataset.manifest['cameras']})."
        )
    total = dataset.num_episodes if cfg.max_episodes is None else min(cfg.max_episodes, dataset.num_episodes)
    n_val = min(cfg.val_episodes, max(0, total - 1))
    if total - n_val < 1:
        raise ValueError(f"train_progress_critic: {cfg.data} holds no episode to train on.")
    train_eps, val_eps = range(total - n_val), range(total - n_val, total)
    train = DemoFrames.from_dataset(dataset, cfg.cameras, train_eps)
    val = DemoFrames.from_dataset(dataset, cfg.cameras, val_eps) if n_val else None
    fail_train_seeds, fail_val_seeds = [], []
    for failures in cfg.failures:
        fdata = DemoDataset(failures)
        if tuple(fdata.manifest["image_size"]) != tuple(dataset.manifest["image_size"]):
            raise ValueError(
                f"train_progress_critic: {failures} is recorded at {fdata.manifest['image_size']}, "
                f"{cfg.data} at {dataset.manifest['image_size']}."
            )
        failed = [i for i, e in enumerate(fdata.manifest["episodes"]) if not e["success"]]
        if not failed:
            raise ValueError(f"train_progress_critic: {failures} holds no failed episode.")
        nf_val = min(cfg.val_failures, len(failed) - 1)
        f_train, f_val = failed[: len(failed) - nf_val], failed[len(failed) - nf_val :]
        train = DemoFrames.concat([train, DemoFrames.from_dataset(fdata, cfg.cameras, f_train)])
        if f_val:
            val = DemoFrames.concat([val, DemoFrames.from_dataset(fdata, cfg.cameras, f_val)])
        fail_train_seeds += [fdata.manifest["episodes"][i]["seed"] for i in f_train]
        fail_val_seeds += [fdata.manifest["episodes"][i]["seed"] for i in f_val]
    instruction = dataset.manifest.get("instruction")
    config = PairwiseProgressCriticConfig(
        cameras=tuple(cfg.cameras), image_size=tuple(dataset.manifest["image_size"]),
        downsample=tuple(cfg.downsample), channels=cfg.channels, feature_dim=cfg.feature_dim,
        hidden_dim=cfg.hidden_dim, instructions=(instruction,) if instruction else (),
    )
    critic = PairwiseProgressCritic(config)
    opt = torch.optim.AdamW(critic.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    val_pairs = sample_pairs(val, 512, cfg, torch.Generator().manual_seed(12345)) if val else None

    def val_loss() -> float | None:
        if val is None:
            return None
        critic.eval()
        with torch.no_grad():
            losses = [critic_loss(critic, val, {k: v[i : i + 128] for k, v in val_pairs.items()}, 0, None).item()
                      for i in range(0, 512, 128)]
        critic.train()
        return sum(losses) / len(losses)

    out = Path(cfg.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    warmup = max(1, min(100, cfg.steps // 20))
    log: list[dict[str, Any]] = []
    start = time.time()
    ema = None
    last_val = None
    done = 0

    def extra(step: int, minutes: float) -> dict[str, Any]:
        return {"train": asdict(cfg), "step": step, "minutes": minutes, "log": log,
                "train_seeds": [dataset.manifest["episodes"][i]["seed"] for i in train_eps],
                "val_seeds": [dataset.manifest["episodes"][i]["seed"] for i in val_eps],
                "failure_train_seeds": fail_train_seeds, "failure_val_seeds": fail_val_seeds}

    bar = tqdm(range(cfg.steps), disable=not progress, desc="train critic")
    for step in bar:
        elapsed = (time.time() - start) / 60
        frac = min(1.0, max(step / cfg.steps, elapsed / cfg.max_minutes if cfg.max_minutes > 0 else 0.0))
        lr = cfg.lr * min(1.0, (step + 1) / warmup) * 0.5 * (1 + math.cos(math.pi * frac))
        for group in opt.param_groups:
            group["lr"] = lr
        pairs = sample_pairs(train, cfg.batch_size, cfg, gen)
        loss = critic_loss(critic, train, pairs, cfg.shift_pixels, gen)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(critic.parameters(), 1.0)
        opt.step()
        done = step + 1
        value = loss.item()
        ema = value if ema is None else 0.98 * ema + 0.02 * value
        if step % cfg.log_every == 0 or step == cfg.steps - 1:
            entry = {"step": step, "loss": value, "loss_ema": ema, "lr": lr, "minutes": elapsed}
            if step % (cfg.log_every * 4) == 0:
                entry["val_loss"] = last_val = val_loss()
            log.append(entry)
            bar.set_postfix(loss=f"{ema:.4f}", val=None if last_val is None else f"{last_val:.4f}")
        if step % cfg.save_every == 0:
            critic.save(out, extra=extra(step, elapsed))
        if cfg.max_minutes > 0 and elapsed > cfg.max_minutes:
            break
    minutes = (time.time() - start) / 60
    final_val = val_loss()
    calibration = demo_calibration(critic, val, cfg.eval_every) if val else None
    summary = {"checkpoint": str(out), "steps": done, "minutes": minutes, "final_loss_ema": ema,
               "final_val_loss": final_val, "train_frames": int(train.lengths.sum()),
               "train_failure_episodes": len(fail_train_seeds), "val_demo_calibration": calibration}
    critic.save(out, extra={**extra(done, minutes), "summary": summary})
    atomic_write_json(out.with_suffix(".json"), {**summary, "config": asdict(cfg), "log": log})
    return summary
