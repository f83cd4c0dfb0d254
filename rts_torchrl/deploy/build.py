"""Builders: the env, memory and policies a :class:`DeployConfig` describes.

Facts come from the layer that knows them: the task's stages, action layout and default
shift from the env task registry, the key size from the key encoder and the policy's token
shape, each progress estimator's signal key from the estimator.
"""

from __future__ import annotations

import torch

from rts_torchrl.deploy.config import DeployConfig, EnvConfig, MemoryConfig, resolve_checkpoint

__all__ = [
    "make_shifts",
    "make_estimator",
    "make_memory",
    "memory_settings",
    "make_env",
    "make_layout",
    "make_guard",
    "make_policy",
    "env_cameras",
    "key_dim_of",
    "base_sampler_name",
]


def make_shifts(env: EnvConfig):
    """The seeded :class:`~rts_torchrl.envs.DeploymentShift` tuple of ``env``."""
    from rts_torchrl.envs import make_shifts as _make

    return _make(env.task, env.shift, seed=int(env.shift_seed))


def key_dim_of(policy, dim: int | None = None) -> int:
    """Size of the retrieval keys of ``policy`` (its token shape under the key encoder,
    or the compact size ``dim``)."""
    from rts_torchrl.modules import RetrievalKeyEncoder

    return RetrievalKeyEncoder.key_dim(policy.token_shape, dim=dim)


def base_sampler_name(cfg: DeployConfig, policy) -> str:
    """The base sampler of an arm: the config's, or the policy kind's own."""
    return cfg.base_sampler or ("flow_euler" if policy.kind == "flow" else "ddim")


def make_estimator(cfg: MemoryConfig, task: str):
    """The progress estimator ``cfg.estimator`` names, for ``task``."""
    from rts_torchrl.envs import get_task
    from rts_torchrl.memory import EnvStageProgress

    if cfg.estimator == "stage":
        return EnvStageProgress(get_task(task).num_stages, signal_key="stage")
    if cfg.estimator == "success":
        return EnvStageProgress(1, signal_key="success")
    from rts_torchrl.critic import CriticProgress

    return CriticProgress.from_checkpoint(str(resolve_checkpoint(cfg.critic)))


def env_cameras(policy, memory=None) -> tuple[str, ...]:
    """Cameras the env renders: the policy's, plus those the memory's estimator reads."""
    cams = list(policy.cameras)
    extra = getattr(getattr(memory, "estimator", None), "cameras", ())
    cams += [c for c in extra if c not in cams]
    return tuple(cams)


def memory_settings(cfg: DeployConfig, policy, num_envs: int) -> tuple[tuple[int, int, int], dict]:
    """``((key_dim, horizon, action_dim), settings)`` of the memory ``cfg.memory`` describes
    (its estimator built once; no ``directory``): what :func:`make_memory` builds, and what a
    fleet robot's :class:`~rts_torchrl.fleet.FleetMemoryReplica` is built with."""
    from rts_torchrl.memory import ApproximateKeyIndex

    m = cfg.memory
    index = None
    if m.index == "auto":
        index = ApproximateKeyIndex(min_size=m.index_min_size, nprobe=m.index_nprobe)
    dims = (key_dim_of(policy, m.key_dim), policy.chunk_size, policy.action_dim)
    return dims, dict(capacity=m.capacity, num_envs=num_envs,
                      estimator=make_estimator(m, cfg.env.task), interval=m.interval, eta=m.eta,
                      verify=m.verify, truncate=m.truncate, index=index,
                      float16_search=m.float16_search)


def make_memory(cfg: DeployConfig, policy, num_envs: int):
    """The success memory ``cfg.memory`` describes, persisted in ``cfg.memory.dir`` if set."""
    from rts_torchrl.memory import SuccessMemory

    dims, settings = memory_settings(cfg, policy, num_envs)
    return SuccessMemory(*dims, directory=cfg.memory.dir, **settings)


def make_env(cfg: DeployConfig, policy, *, transforms=(), cameras=None, video_episodes=None):
    """The (batched) deployment env, with ``transforms`` on the batch (in this process).

    With ``video_episodes`` (episode ordinals), each env renders ``cfg.video.camera`` at the
    control rate in those episodes (``"video_frames"``, for an
    :class:`~rts_torchrl.envs.EpisodeVideo`)."""
    from torchrl.envs import Compose, ParallelEnv, SerialEnv, TransformedEnv

    from rts_torchrl.envs import AlohaBimanualEnv

    shift = make_shifts(cfg.env)
    cameras = tuple(policy.cameras) if cameras is None else tuple(cameras)
    # a policy that reads no image (a state-conditioned LeRobot policy) renders at the
    # estimator's size if the memory's estimator reads cameras
    image_size = {} if policy.image_size is None else {"image_size": tuple(policy.image_size)}
    video = {} if video_episodes is None else {
        "video_camera": cfg.video.camera, "video_size": tuple(cfg.video.size),
        "video_episodes": list(video_episodes)}

    def make_one():
        return AlohaBimanualEnv(cfg.env.task, action_mode=cfg.env.action_mode, cameras=cameras,
                                **image_size, max_steps=cfg.env.max_steps,
                                actions_per_step=cfg.execute, shift=shift, **video)

    if cfg.env.num_envs == 1:
        env = make_one()
    elif cfg.env.parallel:
        env = ParallelEnv(cfg.env.num_envs, make_one, mp_start_method="fork")
    else:
        env = SerialEnv(cfg.env.num_envs, make_one)
    transforms = [t for t in transforms if t is not None]
    return TransformedEnv(env, Compose(*transforms)) if transforms else env


def make_guard(cfg: DeployConfig, on_change=None):
    """The arm's :class:`~rts_torchrl.envs.SteeringGuard`, or ``None`` when disabled."""
    from rts_torchrl.envs.guard import SteeringGuard

    g = cfg.guard
    if not g.enabled:
        return None
    return SteeringGuard(explore=g.explore, backoff_share=g.backoff_share,
                         min_episodes=g.min_episodes, backoff_at=g.backoff_at,
                         resume_at=g.resume_at, seed=int(cfg.seed), on_change=on_change)


def make_layout(env: EnvConfig):
    """The :class:`~rts_torchrl.modules.ActionLayout` of the task's action mode."""
    from rts_torchrl.envs import get_task
    from rts_torchrl.modules import ActionLayout

    return ActionLayout(**get_task(env.task).action_layout(env.action_mode))


def make_policy(cfg: DeployConfig, frozen, memory, arm: str):
    """The arm's policy: the frozen base sampler, or RtS with ``cfg``'s settings."""
    from rts_torchrl.modules import AdaptiveGuidance, RetrievalKeyEncoder, RetrieveThenSteerPolicy
    from rts_torchrl.modules.evidence import (
        EvidenceGuidance,
        PolicyAgreementFilter,
        PolicyAgreementGate,
    )
    from rts_torchrl.modules.samplers import DDIMSampler, FlowEulerSampler, make_sampler

    gen = torch.Generator().manual_seed(int(cfg.seed))
    key_encoder = RetrievalKeyEncoder(dim=cfg.memory.key_dim, seed=cfg.memory.key_seed)
    if arm == "base":
        return RetrieveThenSteerPolicy(frozen, memory, sampler=base_sampler_name(cfg, frozen),
                                       generator=gen, key_encoder=key_encoder)
    r = cfg.rts
    kwargs = {k: v for k, v in cfg.sampler.items() if k != "name"}
    sampler = make_sampler(cfg.sampler["name"], kind=frozen.kind, **kwargs)
    gamma_sim = -1.0 if r.gamma_sim is None else float(r.gamma_sim)
    schedule = dict(s_ref=gamma_sim, s_scale=r.s_scale or 5e-4, alpha=r.alpha, beta=r.beta,
                    gamma=r.gamma, t_min=r.t_min, fixed_t0=r.fixed_t0)
    if r.confidence == "evidence":
        guidance = EvidenceGuidance(memory, min_episodes=r.min_episodes,
                                    full_episodes=r.full_episodes, spread_low=r.spread_low,
                                    spread_high=r.spread_high, action_transform=frozen.normalize,
                                    **schedule)
    else:
        guidance = AdaptiveGuidance(**schedule)
    gate = candidates = None
    # both read the policy's mean action off the base chain's first evaluation: a flow
    # sampler's first velocity or DDIM's first denoised estimate (DDPM and best-of-N have none)
    flow = isinstance(sampler, FlowEulerSampler)
    mean_action = flow or isinstance(sampler, DDIMSampler)
    if r.policy_agreement and mean_action:
        steps = dict(num_steps=frozen.num_steps)
        if not flow:
            grid = sampler.grid(frozen.alphas_cumprod.shape[0], frozen.num_steps).numel()
            steps = dict(num_steps=grid, step_count=lambda t0: sampler.start_steps(
                t0, frozen.alphas_cumprod.shape[0], frozen.num_steps))
        gate = PolicyAgreementGate(low=r.agreement_low, high=r.agreement_high,
                                   action_transform=frozen.normalize,
                                   calibrate=20 if r.agreement_scale == "online" else None,
                                   **steps)
    if r.agreement_filter and mean_action:
        candidates = PolicyAgreementFilter(high=r.agreement_high, action_transform=frozen.normalize)
    rts = RetrieveThenSteerPolicy(
        frozen, memory, layout=make_layout(cfg.env), sampler=sampler, k=r.k,
        key_encoder=key_encoder, task=cfg.env.task if r.same_task else None,
        gamma_sim=gamma_sim, tau=r.tau, use_dtw=r.use_dtw, kappa=r.kappa, guidance=guidance,
        agreement_gate=gate, agreement_filter=candidates, generator=gen,
        background_search=r.background_search,
    )
    if not r.base_steps_during_search:
        rts.base_steps_during_search = False  # the class default is True
    return rts
