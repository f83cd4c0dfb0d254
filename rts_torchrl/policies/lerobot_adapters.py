"""Adapters that expose LeRobot policies through :class:`GenerativePolicy`.

* :class:`LeRobotFlowAdapter` steers the flow-matching heads that share LeRobot's
  ``embed_prefix`` + ``denoise_step`` + ``sample_actions`` API: ``PI0Policy``,
  ``PI05Policy`` and ``SmolVLAPolicy``.
* :class:`LeRobotDiffusionAdapter` steers ``DiffusionPolicy`` (1-D conditional U-Net with a
  diffusers DDPM / DDIM scheduler).

Neither imports LeRobot itself: they wrap a policy object the caller built (import LeRobot
modules with :func:`~rts_torchrl.policies.import_lerobot` where torchvision does not
import, see :mod:`rts_torchrl.policies._lerobot_import`). Written against lerobot 0.4.4.
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor, nn

from rts_torchrl.keys import IMAGE_KEY, INSTRUCTION_KEY, STATE_KEY
from rts_torchrl.policies._lerobot_import import import_lerobot
from rts_torchrl.policies.base import GenerativePolicy, freeze

__all__ = ["LeRobotFlowAdapter", "LeRobotDiffusionAdapter", "default_key_map"]

# LeRobot batch keys (lerobot.utils.constants), spelled out so this module imports without LeRobot
_ACTION = "action"
_OBS_STATE = "observation.state"
_OBS_ENV_STATE = "observation.environment_state"
_OBS_IMAGE = "observation.image"
_OBS_IMAGES = "observation.images"
_LANG_TOKENS = "observation.language.tokens"
_LANG_MASK = "observation.language.attention_mask"
_TASK = "task"


def default_key_map(config, *, language: str | None = None) -> dict[str, NestedKey]:
    """LeRobot batch key -> tensordict key, for every input feature of a LeRobot policy config.

    ``observation.state`` reads ``("observation", "state")``, ``observation.images.<cam>``
    reads ``("observation", "image", <cam>)`` (TorchRL's VLA schema), any other
    ``a.b.c`` reads ``("a", "b", "c")``.

    Args:
        config: a LeRobot ``PreTrainedConfig`` (its ``input_features`` are read).

    Keyword Args:
        language (str, optional): ``"tokens"`` adds the pre-tokenised instruction
            (``observation.language.tokens`` / ``attention_mask`` from
            ``("observation", "language", "tokens")`` / ``(..., "attention_mask")``);
            ``"task"`` adds the raw instruction string ``task`` from
            ``"language_instruction"`` (for a LeRobot preprocessor that tokenises it).
            Defaults to ``None`` (no language).

    Examples:
        >>> from types import SimpleNamespace
        >>> cfg = SimpleNamespace(input_features={"observation.state": None,
        ...                                       "observation.images.top": None})
        >>> default_key_map(cfg)
        {'observation.state': ('observation', 'state'), 'observation.images.top': ('observation', 'image', 'top')}
    """
    key_map: dict[str, NestedKey] = {}
    for name in config.input_features:
        if name == _OBS_STATE:
            key_map[name] = STATE_KEY
        elif name.startswith(_OBS_IMAGES + "."):
            key_map[name] = (*IMAGE_KEY, name[len(_OBS_IMAGES) + 1:])
        elif name == _OBS_IMAGE:
            key_map[name] = IMAGE_KEY
        else:
            key_map[name] = tuple(name.split("."))
    if language == "tokens":
        key_map[_LANG_TOKENS] = ("observation", "language", "tokens")
        key_map[_LANG_MASK] = ("observation", "language", "attention_mask")
    elif language == "task":
        key_map[_TASK] = INSTRUCTION_KEY
    elif language is not None:
        raise ValueError(f"default_key_map: language must be None, 'tokens' or 'task', got {language!r}.")
    return key_map


@contextmanager
def _shadow(obj: object, name: str, value: object) -> Iterator[None]:
    """Temporarily shadows ``obj.name`` with an instance attribute (the model is not edited)."""
    had = name in vars(obj)
    old = vars(obj).get(name)
    object.__setattr__(obj, name, value)
    try:
        yield
    finally:
        if had:
            object.__setattr__(obj, name, old)
        else:
            object.__delattr__(obj, name)


class _LeRobotAdapter(GenerativePolicy):
    """Shared plumbing: freezing, tensordict -> LeRobot batch, action (un)normalisation."""

    def __init__(
        self,
        policy: nn.Module,
        *,
        key_map: dict[str, NestedKey] | None,
        preprocessor: Callable[[dict], dict] | None,
        action_stats: dict | None,
        language: str | None,
    ) -> None:
        super().__init__()
        config = getattr(policy, "config", None)
        if config is None or not hasattr(config, "input_features"):
            raise TypeError(
                f"{type(self).__name__}: expected a LeRobot policy with a `config` "
                f"(PreTrainedConfig), got {type(policy).__name__}."
            )
        self.policy = freeze(policy)
        self.config = config
        self.preprocessor = preprocessor
        self.key_map = dict(key_map) if key_map is not None else default_key_map(config, language=language)
        self.observation_keys = tuple(dict.fromkeys(self.key_map.values()))
        images = [(key, name) for name, key in self.key_map.items()
                  if isinstance(key, tuple) and len(key) == len(IMAGE_KEY) + 1
                  and key[:len(IMAGE_KEY)] == IMAGE_KEY]
        self.cameras = tuple(key[-1] for key, _ in images)
        shapes = [tuple(config.input_features[name].shape) for _, name in images
                  if name in config.input_features]
        self.image_size = tuple(int(d) for d in shapes[0][-2:]) if shapes else None
        action = config.output_features.get(_ACTION) if config.output_features else None
        if action is None:
            raise ValueError(f"{type(self).__name__}: the policy config declares no '{_ACTION}' output feature.")
        self.action_dim = int(action.shape[0])
        self._normalizer = None
        if action_stats is not None:
            norm = import_lerobot("lerobot.processor.normalize_processor")
            self._normalizer = norm.NormalizerProcessorStep(
                features={_ACTION: action}, norm_map=dict(config.normalization_mapping),
                stats={_ACTION: dict(action_stats)},
            )

    def _batch(self, tensordict: TensorDictBase) -> dict:
        batch = {}
        for name, key in self.key_map.items():
            value = tensordict.get(key, None)
            if value is None:
                raise KeyError(
                    f"{type(self).__name__}: LeRobot input {name!r} is read from {key!r}, which the "
                    f"tensordict lacks (keys: {list(tensordict.keys(True, True))}). Pass key_map={{"
                    f"{name!r}: <your key>}} to remap it."
                )
            if hasattr(value, "tolist") and not isinstance(value, Tensor):  # NonTensorData / Stack
                value = value.tolist()
            batch[name] = value
        return self.preprocessor(batch) if self.preprocessor is not None else batch

    def normalize(self, actions: Tensor) -> Tensor:
        """Environment actions -> the policy's normalised space (LeRobot's own normaliser)."""
        if self._normalizer is None:
            return actions
        return self._normalizer._normalize_action(actions, inverse=False)

    def unnormalize(self, x: Tensor) -> Tensor:
        """Normalised actions -> environment actions (the inverse of :meth:`normalize`)."""
        if self._normalizer is None:
            return x
        return self._normalizer._normalize_action(x, inverse=True)


def _token_grid(views: list[Tensor]) -> Tensor:
    """``V`` tensors ``[B, N, C]`` -> ``[B, V, h, w, C]`` (square grid when ``N`` is a square)."""
    tokens = torch.stack([v.float() for v in views], dim=1)
    b, v, n, c = tokens.shape
    side = math.isqrt(n)
    h, w = (side, side) if side * side == n else (1, n)
    return tokens.reshape(b, v, h, w, c)


class LeRobotFlowAdapter(_LeRobotAdapter):
    r"""Steers a LeRobot flow-matching VLA (``PI0Policy``, ``PI05Policy``, ``SmolVLAPolicy``).

    LeRobot's flow heads already use the paper's time convention: training mixes
    :math:`x_t = t\,\epsilon + (1 - t)\,a` with target :math:`u = \epsilon - a`, and
    ``sample_actions`` integrates :math:`x \leftarrow x + \Delta t\, v` with
    :math:`\Delta t = -1/N` from ``t = 1`` (noise) to ``t = 0``. So :meth:`velocity` is
    ``model.denoise_step`` unchanged, and the base Euler sampler over this adapter is
    LeRobot's ``sample_actions`` step for step.

    :meth:`encode` runs LeRobot's own ``sample_actions`` prefix code once per decision
    (images, language, state -> VLM key/value cache) by intercepting the first
    ``denoise_step`` call, and keeps the exact keyword arguments LeRobot passes to it
    (``state`` for pi0; the prefix mask and the cache for all three). The visual patch
    tokens are the per-camera outputs of the backbone's ``embed_image`` (PaliGemma's
    projected SigLIP patches for pi0 / pi0.5, SmolVLM's connector tokens for SmolVLA),
    captured during the same call.

    Padding: LeRobot runs the head on ``max_action_dim`` channels and keeps the first
    ``action_dim``. Training saw the padded channels at :math:`x_t = t\,\epsilon` (the
    padded actions are zero), so the adapter feeds them that path, with :math:`\epsilon`
    drawn once per decision in :meth:`encode`. When ``max_action_dim == action_dim`` the
    sampler reproduces ``sample_actions`` for the same noise; with padding it differs from
    LeRobot, which integrates the padded channels with the (for pi0 untrained) velocity.

    Args:
        policy: the frozen LeRobot policy (frozen in place). RTC, ``compile_model`` and
            SmolVLA's ``adapt_to_pi_aloha`` are not supported.

    Keyword Args:
        key_map (dict, optional): LeRobot batch key -> tensordict key. Defaults to
            :func:`default_key_map` with ``language="task"`` when a preprocessor is given,
            else ``language="tokens"``.
        preprocessor (callable, optional): LeRobot's policy preprocessor pipeline (from
            ``make_pre_post_processors``), applied to the batch dict: it normalises the state
            and tokenises the ``task``. Without it the tensordict must hold normalised inputs
            and the language tokens.
        action_stats (dict, optional): the dataset's action statistics
            (``dataset.meta.stats["action"]``); :meth:`normalize` / :meth:`unnormalize` then
            use LeRobot's ``NormalizerProcessorStep`` with the config's ``ACTION`` mode.
            Defaults to identity (chunks stay in the policy's normalised space).
        generator (torch.Generator, optional): source of the padded channels' noise.

    Examples:
        .. code-block:: python

            from rts_torchrl.policies import LeRobotFlowAdapter, import_lerobot

            pi0 = import_lerobot("lerobot.policies.pi0.modeling_pi0")
            policy = pi0.PI0Policy.from_pretrained("lerobot/pi0_base")
            frozen = LeRobotFlowAdapter(policy, preprocessor=preprocessor,
                                        action_stats=dataset.meta.stats["action"])
            rts = RetrieveThenSteerPolicy(frozen, SuccessMemory(key_dim, frozen.chunk_size,
                                                                frozen.action_dim))
    """

    kind = "flow"

    def __init__(
        self,
        policy: nn.Module,
        *,
        key_map: dict[str, NestedKey] | None = None,
        preprocessor: Callable[[dict], dict] | None = None,
        action_stats: dict | None = None,
        generator: torch.Generator | None = None,
    ) -> None:
        model = getattr(policy, "model", None)
        missing = [m for m in ("embed_prefix", "denoise_step", "sample_actions") if not hasattr(model, m)]
        if missing:
            raise TypeError(
                f"LeRobotFlowAdapter: {type(policy).__name__}.model lacks {missing}; expected a "
                "LeRobot flow policy (PI0Policy, PI05Policy, SmolVLAPolicy). Use "
                "LeRobotDiffusionAdapter for DiffusionPolicy."
            )
        super().__init__(policy, key_map=key_map, preprocessor=preprocessor, action_stats=action_stats,
                         language="task" if preprocessor is not None else "tokens")
        config = self.config
        rtc = getattr(config, "rtc_config", None)
        if rtc is not None and getattr(rtc, "enabled", False):
            raise ValueError("LeRobotFlowAdapter: RTC guidance (config.rtc_config.enabled) is not "
                             "supported; RtS replaces the sampler. Disable rtc_config.")
        if getattr(config, "compile_model", False):
            raise ValueError("LeRobotFlowAdapter: config.compile_model=True compiles sample_actions, "
                             "which encode() must run eagerly. Build the policy with compile_model=False.")
        if getattr(config, "adapt_to_pi_aloha", False):
            raise ValueError("LeRobotFlowAdapter: SmolVLA's adapt_to_pi_aloha is not supported.")
        self.model = model
        self.backbone = next(
            (getattr(model, n) for n in ("paligemma_with_expert", "vlm_with_expert") if hasattr(model, n)),
            None,
        )
        if self.backbone is None or not hasattr(self.backbone, "embed_image"):
            raise TypeError("LeRobotFlowAdapter: the model has no paligemma_with_expert / "
                            "vlm_with_expert backbone with embed_image.")
        self.chunk_size = int(config.chunk_size)
        self.max_action_dim = int(config.max_action_dim)
        if self.max_action_dim < self.action_dim:
            raise ValueError(f"LeRobotFlowAdapter: max_action_dim={self.max_action_dim} < "
                             f"action_dim={self.action_dim}.")
        steps = getattr(config, "num_inference_steps", None) or getattr(config, "num_steps", None)
        self.num_steps = int(steps)
        self._takes_state = "state" in inspect.signature(model.sample_actions).parameters
        self.generator = generator

    def _model_inputs(self, batch: dict) -> list:
        policy = self.policy
        prepare_images = getattr(policy, "_preprocess_images", None) or policy.prepare_images
        images, img_masks = prepare_images(batch)
        args = [images, img_masks, batch[_LANG_TOKENS], batch[_LANG_MASK]]
        if self._takes_state:
            args.append(policy.prepare_state(batch))
        return args

    @torch.no_grad()
    def encode(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = self._batch(tensordict)
        args = self._model_inputs(batch)
        bsz = args[0][0].shape[0]
        device = args[0][0].device
        captured: dict = {}
        views: list[Tensor] = []
        embed_image = self.backbone.embed_image

        def first_step(**kwargs):
            if not captured:
                captured.update(kwargs)
            return torch.zeros_like(kwargs["x_t"])

        def capture_image(image):
            out = embed_image(image)
            views.append(out)
            return out

        noise = torch.zeros(bsz, self.chunk_size, self.max_action_dim, device=device)
        with _shadow(self.model, "denoise_step", first_step), _shadow(self.backbone, "embed_image", capture_image):
            self.model.sample_actions(*args, noise=noise)
        step_kwargs = {k: v for k, v in captured.items() if k not in ("x_t", "timestep")}
        cond = TensorDict({"tokens": _token_grid(views)}, batch_size=[bsz], device=device)
        pad = self.max_action_dim - self.action_dim
        if pad:
            cond.set("pad_noise", torch.randn(bsz, self.chunk_size, pad, generator=self.generator).to(device))
        cond.set_non_tensor("denoise_kwargs", step_kwargs)
        return cond

    @torch.no_grad()
    def velocity(self, x: Tensor, t: Tensor, cond: TensorDictBase) -> Tensor:
        t = torch.as_tensor(t, dtype=torch.float32, device=x.device).expand(x.shape[0])
        x_t = x.to(torch.float32)
        if self.max_action_dim > self.action_dim:
            x_t = torch.cat([x_t, t[:, None, None] * cond.get("pad_noise")], dim=-1)
        v = self.model.denoise_step(**cond.get_non_tensor("denoise_kwargs"), x_t=x_t, timestep=t)
        return v[..., : self.action_dim].to(x.dtype)


class LeRobotDiffusionAdapter(_LeRobotAdapter):
    r"""Steers a LeRobot ``DiffusionPolicy`` through its own diffusers noise scheduler.

    ``alphas_cumprod`` is the policy scheduler's (``policy.diffusion.noise_scheduler``), so
    RtS's prior-guided DDPM / DDIM samplers forward-noise the prior to :math:`n_0` exactly
    as ``scheduler.add_noise`` does and reverse from there. :meth:`denoise` is the policy's
    U-Net :math:`\epsilon_\theta(x_n, n, z)` with :math:`z` the global conditioning LeRobot
    builds (state, environment state, image features); a ``prediction_type="sample"``
    policy's :math:`\hat x_0` is converted to
    :math:`\epsilon = (x_n - \sqrt{\bar\alpha_n}\hat x_0) / \sqrt{1 - \bar\alpha_n}`.

    What RtS's samplers do not reproduce of the diffusers scheduler (the adapter exposes
    them so a caller can check): ``clip_sample`` (LeRobot's default clips
    :math:`\hat x_0` to ``clip_sample_range`` at every step; :attr:`clip_sample_range` is
    ``None`` when off) and DDPM's ``fixed_small`` posterior variance (RtS's stochastic
    DDPM uses :math:`\sigma_n^2 = \beta_n`). With ``clip_sample=False`` the DDIM sampler over
    this adapter equals ``DDIMScheduler.step`` from any :math:`n_0`, and the DDPM sampler
    equals ``DDPMScheduler.step`` with ``variance_type="fixed_large"``.

    Only ``n_obs_steps == 1`` is supported: with more, the policy's horizon starts
    ``n_obs_steps - 1`` steps in the past while memory windows start at the decision step.

    Args:
        policy: the frozen ``DiffusionPolicy`` (frozen in place).

    Keyword Args:
        key_map (dict, optional): LeRobot batch key -> tensordict key. Defaults to
            :func:`default_key_map`. Each entry is one observation ``[B, ...]``.
        preprocessor (callable, optional): LeRobot's policy preprocessor (normalises the
            observations). Without it the tensordict must hold normalised observations.
        action_stats (dict, optional): the dataset's action statistics, as for
            :class:`LeRobotFlowAdapter`.
        token_fn (callable, optional): maps the ``[B, G]`` global conditioning to the
            ``[B, F]`` retrieval token. Defaults to the conditioning itself.

    Examples:
        >>> import pytest
        >>> _ = pytest.importorskip("lerobot")
        >>> import torch
        >>> from rts_torchrl.policies import import_lerobot
        >>> dp = import_lerobot("lerobot.policies.diffusion.modeling_diffusion")
        >>> types = import_lerobot("lerobot.configs.types")
        >>> PF, FT = types.PolicyFeature, types.FeatureType
        >>> config = dp.DiffusionConfig(
        ...     input_features={"observation.state": PF(FT.STATE, (3,)),
        ...                     "observation.environment_state": PF(FT.ENV, (4,))},
        ...     output_features={"action": PF(FT.ACTION, (2,))}, n_obs_steps=1, horizon=8,
        ...     n_action_steps=4, down_dims=(16, 32), n_groups=4, diffusion_step_embed_dim=16,
        ...     num_train_timesteps=20, noise_scheduler_type="DDIM", device="cpu")
        >>> frozen = LeRobotDiffusionAdapter(dp.DiffusionPolicy(config))
        >>> frozen.chunk_size, frozen.action_dim, frozen.alphas_cumprod.shape
        (8, 2, torch.Size([20]))
    """

    kind = "diffusion"

    def __init__(
        self,
        policy: nn.Module,
        *,
        key_map: dict[str, NestedKey] | None = None,
        preprocessor: Callable[[dict], dict] | None = None,
        action_stats: dict | None = None,
        token_fn: Callable[[Tensor], Tensor] | None = None,
    ) -> None:
        model = getattr(policy, "diffusion", None)
        if model is None or not hasattr(model, "noise_scheduler"):
            raise TypeError(
                f"LeRobotDiffusionAdapter: expected a LeRobot DiffusionPolicy (with .diffusion."
                f"noise_scheduler), got {type(policy).__name__}."
            )
        super().__init__(policy, key_map=key_map, preprocessor=preprocessor,
                         action_stats=action_stats, language=None)
        config = self.config
        if int(config.n_obs_steps) != 1:
            raise ValueError(
                f"LeRobotDiffusionAdapter: n_obs_steps={config.n_obs_steps} is not supported: the "
                f"policy's horizon then starts {config.n_obs_steps - 1} step(s) before the decision "
                "step, while RtS memory windows start at it. Use a policy with n_obs_steps=1."
            )
        self.model = model
        self.scheduler = model.noise_scheduler
        self.token_fn = token_fn
        self.chunk_size = int(config.horizon)
        self.num_steps = int(model.num_inference_steps)
        self.prediction_type = str(config.prediction_type)
        self.clip_sample_range = float(config.clip_sample_range) if config.clip_sample else None

    @property
    def alphas_cumprod(self) -> Tensor:
        return self.scheduler.alphas_cumprod

    @property
    def token_shape(self) -> tuple[int, int, int, int]:
        """``(1, 1, 1, G)``: the global conditioning as one token, ``G`` read from the U-Net's
        FiLM input (``cond_dim = diffusion_step_embed_dim + G``). With a ``token_fn`` the
        size is that function's: encode one observation to read it."""
        if self.token_fn is not None:
            return super().token_shape
        film = self.model.unet.down_modules[0][0].cond_encoder[-1]
        return 1, 1, 1, int(film.in_features) - int(self.config.diffusion_step_embed_dim)

    @torch.no_grad()
    def encode(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = self._batch(tensordict)
        obs = {k: v.unsqueeze(1) for k, v in batch.items() if isinstance(v, Tensor)}  # [B, 1, ...]
        if self.config.image_features:
            obs[_OBS_IMAGES] = torch.stack([obs[k] for k in self.config.image_features], dim=-4)
        global_cond = self.model._prepare_global_conditioning(obs)
        feats = global_cond if self.token_fn is None else self.token_fn(global_cond)
        return TensorDict(
            {"global_cond": global_cond, "tokens": feats[:, None, None, None, :]},
            batch_size=global_cond.shape[:1], device=global_cond.device,
        )

    @torch.no_grad()
    def denoise(self, x: Tensor, n: Tensor, cond: TensorDictBase) -> Tensor:
        steps = torch.as_tensor(n, dtype=torch.long, device=x.device).expand(x.shape[0])
        out = self.model.unet(x, steps, global_cond=cond.get("global_cond"))
        if self.prediction_type == "sample":
            abar = self.alphas_cumprod.to(x)[steps].reshape(-1, 1, 1)
            out = (x - abar.sqrt() * out) / (1.0 - abar).sqrt()
        return out
