"""Training LeRobot's own ``DiffusionPolicy`` on a demonstration dataset (``rts train-lerobot``).

The policy, its configuration, its optimiser and learning-rate presets, its loss
(``DiffusionPolicy.forward``) and its pre/post-processors (the dataset statistics live in
LeRobot's ``NormalizerProcessorStep``) are LeRobot's; this module only feeds it our demos:
per step, ``observation.state`` (the 14 joint positions), ``observation.environment_state``
(the object poses the demos record) and the next ``horizon`` actions
(TorchRL's ``ActionChunkTransform``, padded past an episode's end and masked as LeRobot's
``action_is_pad``). The result is a directory ``DiffusionPolicy.from_pretrained`` and
``PolicyProcessorPipeline.from_pretrained`` read, plus ``rts_training.json``;
:func:`load_lerobot_diffusion` loads it as a :class:`LeRobotDiffusionAdapter`.

No image conditioning: LeRobot's image encoder (ResNet) needs torchvision, which does not
import beside this project's torch (docs/lerobot.md), so the policy is state-conditioned
(LeRobot's ``observation.environment_state`` path, the one its PushT-keypoints policy uses).
"""

from __future__ import annotations

import json
import math
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers import RandomSampler
from torchrl.envs.transforms import ActionChunkTransform

from rts_torchrl._io import atomic_write_json
from rts_torchrl.keys import STATE_KEY
from rts_torchrl.policies._lerobot_import import import_lerobot
from rts_torchrl.policies.loading import lerobot_config

__all__ = ["LeRobotDiffusionTrainConfig", "train_lerobot_diffusion", "load_lerobot_diffusion",
           "is_lerobot_checkpoint", "ENV_STATE_KEY"]

#: where the env and the demos keep the object poses
ENV_STATE_KEY = ("observation", "env_state")
_STATE, _ENV, _ACTION = "observation.state", "observation.environment_state", "action"
_SUMMARY = "rts_training.json"
_PREPROCESSOR = "policy_preprocessor.json"


@dataclass
class LeRobotDiffusionTrainConfig:
    """``rts train-lerobot``: settings of :func:`train_lerobot_diffusion`.

    The architecture fields are ``DiffusionConfig``'s (same names); ``clip_sample`` is off so
    RtS's DDIM sampler equals LeRobot's scheduler step for step (docs/lerobot.md).

    Examples:
        >>> LeRobotDiffusionTrainConfig(down_dims=[64, 128]).down_dims
        [64, 128]
        >>> LeRobotDiffusionTrainConfig(horizon=30)
        Traceback (most recent call last):
        ...
        ValueError: LeRobotDiffusionTrainConfig.horizon (30) must be a multiple of 2 ** len(down_dims) = 8 (the U-Net halves it per level).
    """

    data: str = "demos/transfer_cube_ee"
    out: str = "checkpoints/transfer_cube_ee_lerobot_diffusion"
    horizon: int = 32
    n_action_steps: int = 10
    down_dims: list[int] = field(default_factory=lambda: [64, 128, 256])
    kernel_size: int = 5
    n_groups: int = 8
    diffusion_step_embed_dim: int = 128
    num_train_timesteps: int = 100
    num_inference_steps: int = 10
    noise_scheduler_type: str = "DDIM"
    steps: int = 10000
    batch_size: int = 64
    lr: float = 1e-4  #: ``DiffusionConfig.optimizer_lr`` (LeRobot's default)
    warmup_steps: int = 500  #: ``DiffusionConfig.scheduler_warmup_steps`` (LeRobot's default)
    grad_clip_norm: float = 10.0
    max_minutes: float = 60.0
    log_every: int = 50
    save_every: int = 1000
    seed: int = 0
    #: continue from this pretrained directory's weights (same architecture; the
    #: normalisation statistics are recomputed from ``data``)
    init_from: str | None = None

    def __post_init__(self) -> None:
        owner = "LeRobotDiffusionTrainConfig"
        for name in ("data", "out"):
            if not str(getattr(self, name)):
                raise ValueError(f"{owner}.{name} must name a path, got ''.")
        self.down_dims = [int(d) for d in self.down_dims]
        for name in ("horizon", "n_action_steps", "kernel_size", "n_groups",
                     "diffusion_step_embed_dim", "num_train_timesteps", "num_inference_steps",
                     "batch_size", "log_every", "save_every", "warmup_steps"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{owner}.{name} must be an integer >= 1, got {value!r}.")
        if not self.down_dims or min(self.down_dims) < 1:
            raise ValueError(f"{owner}.down_dims must list positive widths, got {self.down_dims!r}.")
        if isinstance(self.steps, bool) or not isinstance(self.steps, int) or self.steps < 0:
            raise ValueError(f"{owner}.steps must be an integer >= 0, got {self.steps!r}.")
        factor = 2 ** len(self.down_dims)
        if self.horizon % factor:
            raise ValueError(f"{owner}.horizon ({self.horizon}) must be a multiple of 2 ** "
                             f"len(down_dims) = {factor} (the U-Net halves it per level).")
        if self.n_action_steps > self.horizon:
            raise ValueError(f"{owner}.n_action_steps ({self.n_action_steps}) must not exceed "
                             f"horizon ({self.horizon}).")
        if self.num_inference_steps > self.num_train_timesteps:
            raise ValueError(f"{owner}.num_inference_steps ({self.num_inference_steps}) must not "
                             f"exceed num_train_timesteps ({self.num_train_timesteps}).")
        if self.noise_scheduler_type not in ("DDIM", "DDPM"):
            raise ValueError(f"{owner}.noise_scheduler_type must be 'DDIM' or 'DDPM', got "
                             f"{self.noise_scheduler_type!r}.")
        for name in ("grad_clip_norm", "max_minutes", "lr"):
            if not float(getattr(self, name)) > 0.0:
                raise ValueError(f"{owner}.{name} must be > 0, got {getattr(self, name)!r}.")


def _lerobot():
    dp = import_lerobot("lerobot.policies.diffusion.modeling_diffusion")
    proc = import_lerobot("lerobot.policies.diffusion.processor_diffusion")
    types = import_lerobot("lerobot.configs.types")
    return dp, proc, types


def _chunks(dataset, horizon: int) -> TensorDict:
    """Every demo step with its next ``horizon`` actions (padded at an episode's end)."""
    chunker = ActionChunkTransform(chunk_size=horizon)
    rows = []
    for i in range(dataset.num_episodes):
        ep = dataset.episode(i)
        if ENV_STATE_KEY not in ep.keys(True):
            raise ValueError(
                f"train_lerobot_diffusion: {dataset.path} records no {ENV_STATE_KEY} (object "
                "poses); record the demos again with `rts demos` (it saves them since this "
                "trainer exists).")
        window = chunker(TensorDict({"action": ep["action"].unsqueeze(0)}, batch_size=[1, ep.shape[0]]))
        rows.append(TensorDict({
            _STATE: ep[STATE_KEY].float(), _ENV: ep[ENV_STATE_KEY].float(),
            _ACTION: window["vla_action", "chunk"][0].float(), "action_is_pad": window["action_is_pad"][0],
        }, batch_size=ep.shape).clone())
    return torch.cat(rows, 0)


def _stats(dataset) -> dict[str, dict[str, torch.Tensor]]:
    """LeRobot's per-feature statistics (``min``, ``max``, ``mean``, ``std``) of the demos."""
    steps = dataset.steps
    out = {}
    for name, key in ((_STATE, STATE_KEY), (_ENV, ENV_STATE_KEY), (_ACTION, "action")):
        x = steps[key].float()
        out[name] = {"min": x.min(0).values, "max": x.max(0).values, "mean": x.mean(0),
                     "std": x.std(0)}
    return out


def _save(policy, preprocessor, postprocessor, out: Path, summary: dict) -> None:
    """Writes the pretrained directory whole, then swaps it in (a kill leaves the old one)."""
    tmp = out.with_name(out.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    policy.save_pretrained(tmp)
    preprocessor.save_pretrained(tmp)
    postprocessor.save_pretrained(tmp)
    atomic_write_json(tmp / _SUMMARY, summary)
    old = out.with_name(out.name + ".old")
    if out.exists():
        if old.exists():
            shutil.rmtree(old)
        out.rename(old)
    tmp.rename(out)
    if old.exists():
        shutil.rmtree(old)


def train_lerobot_diffusion(cfg: LeRobotDiffusionTrainConfig, *, progress: bool = True) -> dict:
    """Trains LeRobot's ``DiffusionPolicy`` on ``cfg.data`` and saves it to ``cfg.out``.

    LeRobot's optimiser and scheduler presets (``DiffusionConfig.get_optimizer_preset`` /
    ``get_scheduler_preset``: Adam at ``lr``, cosine after ``warmup_steps``), its loss, its
    normaliser (MIN_MAX for state and action, built from the demos' statistics). The
    directory is rewritten every ``save_every`` steps and at the end (or when
    ``max_minutes`` is reached).

    Returns:
        the summary also written to ``cfg.out/rts_training.json``.
    """
    from tqdm import tqdm

    from rts_torchrl.envs.demos import DemoDataset

    if not isinstance(cfg, LeRobotDiffusionTrainConfig):
        raise TypeError("train_lerobot_diffusion: expected a LeRobotDiffusionTrainConfig, got "
                        f"{type(cfg).__name__}.")
    dp, proc, types = _lerobot()
    torch.manual_seed(cfg.seed)
    dataset = DemoDataset(cfg.data)
    data = _chunks(dataset, cfg.horizon)
    stats = _stats(dataset)
    PF, FT = types.PolicyFeature, types.FeatureType
    config = dp.DiffusionConfig(
        input_features={_STATE: PF(FT.STATE, tuple(data[_STATE].shape[1:])),
                        _ENV: PF(FT.ENV, tuple(data[_ENV].shape[1:]))},
        output_features={_ACTION: PF(FT.ACTION, tuple(data[_ACTION].shape[2:]))},
        n_obs_steps=1, horizon=cfg.horizon, n_action_steps=cfg.n_action_steps,
        drop_n_last_frames=0, down_dims=tuple(cfg.down_dims), kernel_size=cfg.kernel_size,
        n_groups=cfg.n_groups, diffusion_step_embed_dim=cfg.diffusion_step_embed_dim,
        noise_scheduler_type=cfg.noise_scheduler_type, num_train_timesteps=cfg.num_train_timesteps,
        num_inference_steps=cfg.num_inference_steps, clip_sample=False, device="cpu",
        optimizer_lr=float(cfg.lr), scheduler_warmup_steps=cfg.warmup_steps,
    )
    policy = dp.DiffusionPolicy(config)
    if cfg.init_from is not None:
        start = dp.DiffusionPolicy.from_pretrained(str(cfg.init_from))
        try:
            policy.load_state_dict(start.state_dict())
        except RuntimeError as err:
            raise ValueError(f"train_lerobot_diffusion: init_from={cfg.init_from} has another "
                             f"architecture than the requested one ({str(err).splitlines()[0]}).") from None
    preprocessor, postprocessor = proc.make_diffusion_pre_post_processors(config, stats)
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(data.shape[0]),
                                    sampler=RandomSampler(), batch_size=cfg.batch_size)
    buffer.extend(data)
    optimizer = config.get_optimizer_preset().build(policy.get_optim_params())
    scheduler = config.get_scheduler_preset().build(optimizer, max(1, cfg.steps))
    out = Path(cfg.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    log: list[dict] = []
    start, ema, done = time.time(), None, 0

    def summary(step: int) -> dict:
        return {"config": asdict(cfg), "steps": step, "minutes": (time.time() - start) / 60,
                "final_loss_ema": ema, "samples": int(data.shape[0]),
                "parameters": sum(p.numel() for p in policy.parameters()),
                "demos": {"path": str(cfg.data), "episodes": dataset.num_episodes,
                          "steps": len(dataset)}, "log": log}

    policy.train()
    bar = tqdm(range(cfg.steps), disable=not progress, desc="train-lerobot")
    for step in bar:
        rows = buffer.sample()
        batch = preprocessor({_STATE: rows[_STATE], _ENV: rows[_ENV], _ACTION: rows[_ACTION]})
        batch = {_STATE: batch[_STATE].unsqueeze(1), _ENV: batch[_ENV].unsqueeze(1),
                 _ACTION: batch[_ACTION], "action_is_pad": rows["action_is_pad"]}
        loss, _ = policy.forward(batch)
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.grad_clip_norm)
        optimizer.step()
        scheduler.step()
        done = step + 1
        value = float(loss.detach())
        if not math.isfinite(value):
            raise RuntimeError(f"train_lerobot_diffusion: the loss became {value} at step {step}; "
                               "nothing more is saved (the last saved directory is intact).")
        ema = value if ema is None else 0.98 * ema + 0.02 * value
        if step % cfg.log_every == 0:
            log.append({"step": step, "loss": value, "loss_ema": ema,
                        "minutes": (time.time() - start) / 60})
            bar.set_postfix(loss=f"{ema:.4f}")
        if done % cfg.save_every == 0:
            policy.eval()
            _save(policy, preprocessor, postprocessor, out, summary(done))
            policy.train()
        if (time.time() - start) / 60 > cfg.max_minutes:
            break
    policy.eval()
    result = summary(done)
    _save(policy, preprocessor, postprocessor, out, result)
    return result


def is_lerobot_checkpoint(path) -> bool:
    """Whether ``path`` is a LeRobot pretrained-policy directory (``config.json`` with a
    ``type``), as :func:`train_lerobot_diffusion` writes."""
    return lerobot_config(path) is not None


def load_lerobot_diffusion(path):
    """The :class:`~rts_torchrl.policies.LeRobotDiffusionAdapter` of a saved ``DiffusionPolicy``.

    The policy is ``DiffusionPolicy.from_pretrained(path)``, the preprocessor
    ``PolicyProcessorPipeline.from_pretrained(path, config_filename="policy_preprocessor.json")``
    (it normalises the observations), the action statistics those of its normaliser; the
    object poses are read from ``("observation", "env_state")``.

    Raises:
        ValueError: ``path`` is not a LeRobot ``diffusion`` policy directory.
    """
    from rts_torchrl.policies.lerobot_adapters import LeRobotDiffusionAdapter, default_key_map

    p = Path(path)
    config = lerobot_config(p)
    if config is None:
        raise ValueError(f"load_lerobot_diffusion: {path} is not a LeRobot pretrained-policy "
                         "directory (no config.json with a 'type'); train one with "
                         "`rts train-lerobot`.")
    kind = config["type"]
    if kind != "diffusion":
        raise ValueError(f"load_lerobot_diffusion: {path} holds a LeRobot {kind!r} policy, not "
                         "'diffusion'.")
    dp = import_lerobot("lerobot.policies.diffusion.modeling_diffusion")
    processor = import_lerobot("lerobot.processor")
    policy = dp.DiffusionPolicy.from_pretrained(str(p))
    preprocessor = processor.PolicyProcessorPipeline.from_pretrained(
        str(p), config_filename=_PREPROCESSOR)
    normalizer = next((s for s in preprocessor.steps
                       if type(s).__name__ == "NormalizerProcessorStep"), None)
    if normalizer is None or _ACTION not in normalizer.stats:
        raise ValueError(f"load_lerobot_diffusion: {p / _PREPROCESSOR} holds no action "
                         "statistics (a NormalizerProcessorStep with 'action').")
    key_map = default_key_map(policy.config)
    if _ENV in key_map:  # the object poses live where the env and the demos keep them
        key_map[_ENV] = ENV_STATE_KEY
    adapter = LeRobotDiffusionAdapter(policy, key_map=key_map, preprocessor=preprocessor,
                                      action_stats=normalizer.stats[_ACTION])
    adapter.extra = json.loads((p / _SUMMARY).read_text()) if (p / _SUMMARY).is_file() else {}
    return adapter
