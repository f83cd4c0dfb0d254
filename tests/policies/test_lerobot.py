"""LeRobot adapters (the optional ``lerobot`` extra) against LeRobot 0.4.4's own code.

Diffusion Policy: a real, small, randomly initialised ``DiffusionPolicy`` (state +
environment state, no image encoder), compared with LeRobot's ``generate_actions`` and with
hand-run diffusers schedulers.

Flow (pi0, SmolVLA): their backbones cannot be built here (pi0 / pi0.5 need LeRobot's
patched transformers; SmolVLA downloads its SmolVLM config and processor by name). The
tests run LeRobot's *own* ``PI0Pytorch.sample_actions`` / ``VLAFlowMatching.sample_actions``
and ``PI0Policy._preprocess_images`` / ``SmolVLAPolicy.prepare_images`` / ``prepare_state``
with real ``PI0Config`` / ``SmolVLAConfig`` objects, around a small stand-in network that
implements the ``embed_prefix`` / backbone ``forward`` / ``denoise_step`` contract in place
of PaliGemma / SmolVLM.
"""

import math

import pytest
import torch
from tensordict import TensorDict
from torch import nn

pytest.importorskip("lerobot")

pytestmark = pytest.mark.lerobot

from rts_torchrl.memory import SuccessMemory  # noqa: E402
from rts_torchrl.modules import (  # noqa: E402
    DDIMSampler,
    FlowEulerSampler,
    PriorGuidedDDIMSampler,
    PriorGuidedDDPMSampler,
    PriorGuidedFlowSampler,
    RetrieveThenSteerPolicy,
)
from rts_torchrl.policies import (  # noqa: E402
    LeRobotDiffusionAdapter,
    LeRobotFlowAdapter,
    import_lerobot,
    parameter_hash,
)
from rts_torchrl.policies._lerobot_import import torchvision_importable  # noqa: E402

types = import_lerobot("lerobot.configs.types")
dp = import_lerobot("lerobot.policies.diffusion.modeling_diffusion")
pi0 = import_lerobot("lerobot.policies.pi0.modeling_pi0")
smolvla = import_lerobot("lerobot.policies.smolvla.modeling_smolvla")
PF, FT = types.PolicyFeature, types.FeatureType

S, E, A, H, T = 3, 5, 2, 8, 20  # state, env state, action dims; horizon; train timesteps


def make_dp(scheduler="DDIM", *, prediction_type="epsilon", clip_sample=False, n_obs_steps=1,
            num_inference_steps=5, seed=0):
    config = dp.DiffusionConfig(
        input_features={"observation.state": PF(FT.STATE, (S,)),
                        "observation.environment_state": PF(FT.ENV, (E,))},
        output_features={"action": PF(FT.ACTION, (A,))},
        n_obs_steps=n_obs_steps, horizon=H, n_action_steps=4, down_dims=(16, 32), n_groups=4,
        diffusion_step_embed_dim=16, num_train_timesteps=T, noise_scheduler_type=scheduler,
        num_inference_steps=num_inference_steps, prediction_type=prediction_type,
        clip_sample=clip_sample, device="cpu",
    )
    torch.manual_seed(seed)
    return dp.DiffusionPolicy(config)


def observations(batch=3, seed=1):
    gen = torch.Generator().manual_seed(seed)
    state, env = torch.randn(batch, S, generator=gen), torch.randn(batch, E, generator=gen)
    td = TensorDict({("observation", "state"): state, ("observation", "environment_state"): env},
                    batch_size=[batch])
    lerobot_batch = {"observation.state": state[:, None], "observation.environment_state": env[:, None]}
    return td, lerobot_batch


def hand_run(scheduler, unet, global_cond, x, n0, generator=None):
    """diffusers reverse loop over the scheduler's timesteps, from timestep n0 on."""
    for t in scheduler.timesteps:
        if int(t) > n0:
            continue
        out = unet(x, torch.full((x.shape[0],), int(t), dtype=torch.long), global_cond=global_cond)
        x = scheduler.step(out, t, x, generator=generator).prev_sample
    return x


class TestDiffusionAdapter:
    def test_attributes_and_schedule(self):
        policy = make_dp()
        frozen = LeRobotDiffusionAdapter(policy)
        assert frozen.kind == "diffusion"
        assert (frozen.chunk_size, frozen.action_dim, frozen.num_steps) == (H, A, 5)
        assert frozen.alphas_cumprod is policy.diffusion.noise_scheduler.alphas_cumprod
        assert frozen.alphas_cumprod.shape == (T,)
        assert frozen.clip_sample_range is None
        assert LeRobotDiffusionAdapter(make_dp(clip_sample=True)).clip_sample_range == 1.0
        assert frozen.observation_keys == (("observation", "state"), ("observation", "environment_state"))
        assert not policy.training and all(not p.requires_grad for p in policy.parameters())

    def test_denoise_is_the_unet_on_lerobots_conditioning(self):
        policy = make_dp()
        frozen = LeRobotDiffusionAdapter(policy)
        td, batch = observations()
        cond = frozen.encode(td)
        global_cond = policy.diffusion._prepare_global_conditioning(batch)
        torch.testing.assert_close(cond["global_cond"], global_cond)
        assert cond["tokens"].shape == (3, 1, 1, 1, global_cond.shape[-1])
        x, n = torch.randn(3, H, A), torch.tensor([0, 7, 19])
        expected = policy.diffusion.unet(x, n, global_cond=global_cond)
        torch.testing.assert_close(frozen.denoise(x, n, cond), expected)

    def test_base_ddim_equals_lerobot_generate_actions(self):
        policy = make_dp("DDIM")
        frozen = LeRobotDiffusionAdapter(policy)
        td, batch = observations()
        noise = torch.randn(3, H, A, generator=torch.Generator().manual_seed(2))
        ours = DDIMSampler(num_inference_steps=frozen.num_steps)(frozen, frozen.encode(td), noise)
        ref = policy.diffusion.generate_actions(batch, noise=noise.clone())  # first n_action_steps
        torch.testing.assert_close(ours[:, :4], ref, rtol=1e-5, atol=1e-5)

    def test_prior_guided_ddim_equals_diffusers_from_n0(self):
        policy = make_dp("DDIM")
        frozen = LeRobotDiffusionAdapter(policy)
        td, _ = observations()
        cond = frozen.encode(td)
        gen = torch.Generator().manual_seed(3)
        prior, noise = torch.randn(3, H, A, generator=gen), torch.randn(3, H, A, generator=gen)
        t0 = torch.tensor([0.3, 0.65, 1.0])
        has_prior = torch.tensor([True, True, False])
        ours = PriorGuidedDDIMSampler(num_inference_steps=frozen.num_steps)(
            frozen, cond, noise, prior=prior, t0=t0, has_prior=has_prior)
        scheduler = policy.diffusion.noise_scheduler
        scheduler.set_timesteps(frozen.num_steps)  # timesteps 16, 12, 8, 4, 0
        assert scheduler.timesteps.tolist() == [16, 12, 8, 4, 0]
        for i, n0 in enumerate([4, 12, 16]):  # grid steps closest to round(t0 T) - 1 = 5, 12; none
            x = noise[i:i + 1]
            if has_prior[i]:
                x = scheduler.add_noise(prior[i:i + 1], x, torch.tensor([n0]))
            ref = hand_run(scheduler, policy.diffusion.unet, cond["global_cond"][i:i + 1], x, n0)
            torch.testing.assert_close(ours[i:i + 1], ref, rtol=1e-5, atol=1e-5)

    def test_prior_guided_ddpm_equals_diffusers_fixed_large(self):
        # LeRobot's DDPMScheduler uses variance_type="fixed_small"; RtS's DDPM uses sigma^2 = beta,
        # i.e. diffusers' "fixed_large": compare against that, with the same noise stream.
        policy = make_dp("DDPM", num_inference_steps=None)
        frozen = LeRobotDiffusionAdapter(policy)
        assert frozen.num_steps == T
        td, _ = observations(batch=2)
        cond = frozen.encode(td)
        gen = torch.Generator().manual_seed(4)
        prior, noise = torch.randn(2, H, A, generator=gen), torch.randn(2, H, A, generator=gen)
        t0 = torch.tensor([0.4, 0.4])
        sampler = PriorGuidedDDPMSampler(generator=torch.Generator().manual_seed(5))
        ours = sampler(frozen, cond, noise, prior=prior, t0=t0, has_prior=torch.tensor([True, True]))
        cls = type(policy.diffusion.noise_scheduler)
        reference = cls.from_config(policy.diffusion.noise_scheduler.config, variance_type="fixed_large")
        reference.set_timesteps(T)
        n0 = round(0.4 * T) - 1
        x = reference.add_noise(prior, noise, torch.tensor([n0, n0]))
        ref = hand_run(reference, policy.diffusion.unet, cond["global_cond"], x, n0,
                       generator=torch.Generator().manual_seed(5))
        torch.testing.assert_close(ours, ref, rtol=1e-4, atol=1e-4)

    def test_sample_prediction_is_converted_to_epsilon(self):
        policy = make_dp(prediction_type="sample")
        frozen = LeRobotDiffusionAdapter(policy)
        td, _ = observations()
        cond = frozen.encode(td)
        x, n = torch.randn(3, H, A), torch.tensor([3, 3, 3])
        x0 = policy.diffusion.unet(x, n, global_cond=cond["global_cond"])
        abar = policy.diffusion.noise_scheduler.alphas_cumprod[3]
        eps = frozen.denoise(x, n, cond)
        torch.testing.assert_close(eps, (x - abar.sqrt() * x0) / (1 - abar).sqrt())
        # the DDIM x0 estimate from this epsilon is the network's x0
        torch.testing.assert_close((x - (1 - abar).sqrt() * eps) / abar.sqrt(), x0, rtol=1e-5, atol=1e-5)

    def test_min_max_action_normalisation(self):
        stats = {"min": torch.tensor([-2.0, 0.0]), "max": torch.tensor([2.0, 10.0]),
                 "mean": torch.zeros(2), "std": torch.ones(2)}
        frozen = LeRobotDiffusionAdapter(make_dp(), action_stats=stats)
        actions = torch.tensor([[[-2.0, 0.0], [0.0, 5.0], [2.0, 10.0]]])
        normed = frozen.normalize(actions)
        torch.testing.assert_close(normed, torch.tensor([[[-1.0, -1.0], [0.0, 0.0], [1.0, 1.0]]]))
        torch.testing.assert_close(frozen.unnormalize(normed), actions)

    def test_retrieve_then_steer_end_to_end(self):
        policy = make_dp("DDIM")
        before = parameter_hash(policy)
        stats = {"min": -torch.ones(A) * 3, "max": torch.ones(A) * 3}
        frozen = LeRobotDiffusionAdapter(policy, action_stats=stats)
        td, _ = observations(batch=2)
        key_dim = frozen.encode(td)["tokens"].shape[-1]
        memory = SuccessMemory(key_dim, H, A)
        rts = RetrieveThenSteerPolicy(frozen, memory, sampler=PriorGuidedDDIMSampler(num_inference_steps=5))
        noise = torch.randn(2, H, A, generator=torch.Generator().manual_seed(6))
        out = rts(td.clone().set(("rts", "noise"), noise))
        base = DDIMSampler(num_inference_steps=5)(frozen, frozen.encode(td), noise)
        torch.testing.assert_close(out["vla_action", "chunk"], frozen.unnormalize(base))
        assert not out["rts", "has_prior"].any()
        memory.extend(out["rts", "key"], torch.full((2, H, A), 1.5))
        out = rts(td.clone().set(("rts", "noise"), noise))
        assert out["rts", "has_prior"].all()
        torch.testing.assert_close(out["rts", "prior"], torch.full((2, H, A), 1.5))
        assert (out["rts", "t0"] < 1).all()
        assert parameter_hash(policy) == before

    def test_n_obs_steps_above_one_rejected(self):
        with pytest.raises(ValueError, match="n_obs_steps=2"):
            LeRobotDiffusionAdapter(make_dp(n_obs_steps=2))

    def test_not_a_diffusion_policy(self):
        with pytest.raises(TypeError, match="DiffusionPolicy"):
            LeRobotDiffusionAdapter(nn.Linear(2, 2))

    @pytest.mark.skipif(torchvision_importable(), reason="torchvision imports here")
    def test_image_encoder_needs_torchvision(self):
        config = dp.DiffusionConfig(
            input_features={"observation.state": PF(FT.STATE, (S,)),
                            "observation.images.top": PF(FT.VISUAL, (3, 32, 32))},
            output_features={"action": PF(FT.ACTION, (A,))}, n_obs_steps=1, horizon=H,
            down_dims=(16, 32), n_groups=4, device="cpu")
        with pytest.raises(ImportError, match="torchvision"):
            dp.DiffusionPolicy(config)


# ---------------------------------------------------------------------------------------------
# Flow heads: LeRobot's own sampling loop and input preparation around a stand-in network.

D, V_GRID, L_TOK = 16, 4, 5  # stand-in width, patch grid side, language tokens


class StandInBackbone(nn.Module):
    """Stand-in for PaliGemmaWithExpertModel / SmolVLMWithExpertModel: patch embedding and a
    "key/value cache" that is the masked mean of the prefix."""

    def __init__(self):
        super().__init__()
        self.patch = nn.Linear(3, D)
        self.lang = nn.Embedding(11, D)
        lm_config = type("Cfg", (), {"_attn_implementation": "eager"})()
        lm = type("LM", (), {"config": lm_config})()
        self.paligemma = type("PG", (), {"language_model": lm})()

    def embed_image(self, image):
        grid = nn.functional.adaptive_avg_pool2d(image, V_GRID)  # [B, 3, 4, 4]
        return self.patch(grid.flatten(2).transpose(1, 2))      # [B, 16, D]

    def forward(self, attention_mask, position_ids, past_key_values, inputs_embeds, use_cache=None,
                fill_kv_cache=None, adarms_cond=None):
        prefix = inputs_embeds[0]
        mask = (position_ids >= 0).float()[..., None]
        return [prefix, None], (prefix * mask).sum(1) / mask.sum(1)


class StandInHead(nn.Module):
    def __init__(self, config, *, state_in_prefix):
        super().__init__()
        self.config = config
        self.rtc_processor = None
        self.state_in_prefix = state_in_prefix
        self.state_proj = nn.Linear(config.max_state_dim, D)
        self.net = nn.Sequential(nn.Linear(config.max_action_dim + 2 * D + 1, 32), nn.Tanh(),
                                 nn.Linear(32, config.max_action_dim))

    def embed_prefix(self, images, img_masks, lang_tokens, lang_masks, state=None):
        embs = [self.backbone.embed_image(img) for img in images]
        masks = [m[:, None].expand(-1, e.shape[1]) for m, e in zip(img_masks, embs)]
        embs.append(self.backbone.lang(lang_tokens))
        masks.append(lang_masks)
        if state is not None:
            embs.append(self.state_proj(state)[:, None])
            masks.append(torch.ones(state.shape[0], 1, dtype=torch.bool))
        pad = torch.cat(masks, 1)
        return torch.cat(embs, 1), pad, torch.zeros_like(pad)

    def head(self, x_t, timestep, kv, state):
        b, h, _ = x_t.shape
        ctx = torch.cat([kv, self.state_proj(state) if state is not None else torch.zeros_like(kv)], -1)
        inp = torch.cat([x_t, ctx[:, None].expand(b, h, -1), timestep[:, None, None].expand(b, h, 1)], -1)
        return self.net(inp)


class StandInPi0(StandInHead):
    sample_actions = pi0.PI0Pytorch.sample_actions  # LeRobot's loop, unchanged
    _prepare_attention_masks_4d = pi0.PI0Pytorch._prepare_attention_masks_4d
    _rtc_enabled = pi0.PI0Pytorch._rtc_enabled
    sample_noise = pi0.PI0Pytorch.sample_noise

    def __init__(self, config):
        super().__init__(config, state_in_prefix=False)
        self.paligemma_with_expert = StandInBackbone()

    @property
    def backbone(self):
        return self.paligemma_with_expert

    def embed_prefix(self, images, img_masks, lang_tokens, lang_masks):
        return super().embed_prefix(images, img_masks, lang_tokens, lang_masks)

    def denoise_step(self, state, prefix_pad_masks, past_key_values, x_t, timestep):
        return self.head(x_t, timestep, past_key_values, state)


class StandInSmolVLA(StandInHead):
    sample_actions = smolvla.VLAFlowMatching.sample_actions
    _rtc_enabled = smolvla.VLAFlowMatching._rtc_enabled
    sample_noise = smolvla.VLAFlowMatching.sample_noise

    def __init__(self, config):
        super().__init__(config, state_in_prefix=True)
        self.vlm_with_expert = StandInBackbone()

    @property
    def backbone(self):
        return self.vlm_with_expert

    def denoise_step(self, prefix_pad_masks, past_key_values, x_t, timestep):
        return self.head(x_t, timestep, past_key_values, None)


class StandInPi0Policy(nn.Module):
    _preprocess_images = pi0.PI0Policy._preprocess_images
    prepare_state = pi0.PI0Policy.prepare_state

    def __init__(self, config):
        super().__init__()
        self.config = config
        self.model = StandInPi0(config)


class StandInSmolVLAPolicy(nn.Module):
    prepare_images = smolvla.SmolVLAPolicy.prepare_images
    prepare_state = smolvla.SmolVLAPolicy.prepare_state

    def __init__(self, config):
        super().__init__()
        self.config = config
        self.model = StandInSmolVLA(config)


FLOW_FEATURES = dict(
    input_features={"observation.state": PF(FT.STATE, (S,)),
                    "observation.images.top": PF(FT.VISUAL, (3, 16, 16)),
                    "observation.images.wrist": PF(FT.VISUAL, (3, 16, 16))},
    output_features={"action": PF(FT.ACTION, (A,))},
)


def make_flow(family, *, max_action_dim=A, chunk=6, steps=10, seed=0):
    torch.manual_seed(seed)
    if family == "pi0":
        config = pi0.PI0Config(**FLOW_FEATURES, chunk_size=chunk, n_action_steps=chunk,
                               max_action_dim=max_action_dim, max_state_dim=4,
                               num_inference_steps=steps, image_resolution=(16, 16), device="cpu")
        return StandInPi0Policy(config)
    config = smolvla.SmolVLAConfig(**FLOW_FEATURES, chunk_size=chunk, n_action_steps=chunk,
                                   max_action_dim=max_action_dim, max_state_dim=4, num_steps=steps,
                                   resize_imgs_with_padding=None, device="cpu")
    return StandInSmolVLAPolicy(config)


def flow_inputs(batch=3, seed=1):
    gen = torch.Generator().manual_seed(seed)
    td = TensorDict({
        ("observation", "state"): torch.randn(batch, S, generator=gen),
        ("observation", "image", "top"): torch.rand(batch, 3, 16, 16, generator=gen),
        ("observation", "image", "wrist"): torch.rand(batch, 3, 16, 16, generator=gen),
        ("observation", "language", "tokens"): torch.randint(0, 11, (batch, L_TOK), generator=gen),
        ("observation", "language", "attention_mask"): torch.ones(batch, L_TOK, dtype=torch.bool),
    }, batch_size=[batch])
    return td


def lerobot_sample(policy, td, noise):
    """LeRobot's own path: its input preparation + model.sample_actions, truncated to action_dim."""
    batch = {"observation.state": td["observation", "state"],
             "observation.images.top": td["observation", "image", "top"],
             "observation.images.wrist": td["observation", "image", "wrist"]}
    prepare = getattr(policy, "_preprocess_images", None) or policy.prepare_images
    images, masks = prepare(batch)
    args = [images, masks, td["observation", "language", "tokens"],
            td["observation", "language", "attention_mask"], policy.prepare_state(batch)]
    return policy.model.sample_actions(*args, noise=noise)[..., :A]


class DenoiseSpy:
    def __init__(self, model):
        self.model, self.calls = model, []
        self.inner = model.denoise_step

    def __enter__(self):
        def spy(**kwargs):
            self.calls.append((kwargs["x_t"].clone(), kwargs["timestep"].clone()))
            return self.inner(**kwargs)
        self.model.denoise_step = spy
        return self

    def __exit__(self, *exc):
        del self.model.denoise_step


@pytest.mark.parametrize("family", ["pi0", "smolvla"])
class TestFlowAdapter:
    def test_attributes(self, family):
        policy = make_flow(family, max_action_dim=5, chunk=6, steps=7)
        frozen = LeRobotFlowAdapter(policy)
        assert frozen.kind == "flow"
        assert (frozen.chunk_size, frozen.action_dim, frozen.max_action_dim, frozen.num_steps) == (6, A, 5, 7)
        assert ("observation", "image", "top") in frozen.observation_keys
        assert ("observation", "language", "tokens") in frozen.observation_keys
        assert all(not p.requires_grad for p in policy.parameters())

    def test_base_sampler_reproduces_lerobot_sample_actions(self, family):
        policy = make_flow(family)
        frozen = LeRobotFlowAdapter(policy)
        td = flow_inputs()
        noise = torch.randn(3, 6, A, generator=torch.Generator().manual_seed(2))
        ref = lerobot_sample(policy, td, noise.clone())
        ours = FlowEulerSampler()(frozen, frozen.encode(td), noise)
        torch.testing.assert_close(ours, ref, rtol=1e-5, atol=1e-6)
        # t0 = 1 through the prior-guided sampler is the base sampler
        guided = PriorGuidedFlowSampler()(frozen, frozen.encode(td), noise, prior=torch.ones(3, 6, A),
                                          t0=torch.ones(3), has_prior=torch.ones(3, dtype=torch.bool))
        torch.testing.assert_close(guided, ours)

    def test_prior_start_and_step_count(self, family):
        policy = make_flow(family, steps=10)
        frozen = LeRobotFlowAdapter(policy)
        td = flow_inputs(batch=2)
        cond = frozen.encode(td)
        gen = torch.Generator().manual_seed(3)
        prior, noise = torch.randn(2, 6, A, generator=gen), torch.randn(2, 6, A, generator=gen)
        t0 = torch.tensor([0.35, 0.35])
        with DenoiseSpy(policy.model) as spy:
            out = PriorGuidedFlowSampler()(frozen, cond, noise, prior=prior, t0=t0,
                                           has_prior=torch.tensor([True, True]))
        assert len(spy.calls) == math.ceil(0.35 * 10)  # 4 velocity evaluations instead of 10
        x_first, t_first = spy.calls[0]
        torch.testing.assert_close(x_first, 0.65 * prior + 0.35 * noise)  # (1 - t0) prior + t0 eps
        torch.testing.assert_close(t_first, t0)
        torch.testing.assert_close(spy.calls[1][1], t0 - 0.1)  # base step size 1/N
        # hand Euler with LeRobot's update x <- x + dt v, dt = -1/N, last step shortened to t = 0
        x, t = 0.65 * prior + 0.35 * noise, 0.35
        while t > 1e-9:
            dt = min(t, 0.1)
            x = x - dt * frozen.velocity(x, torch.full((2,), t), cond)
            t -= dt
        torch.testing.assert_close(out, x, rtol=1e-5, atol=1e-6)

    def test_padded_channels_follow_the_training_path(self, family):
        policy = make_flow(family, max_action_dim=5)
        frozen = LeRobotFlowAdapter(policy, generator=torch.Generator().manual_seed(0))
        td = flow_inputs(batch=2)
        cond = frozen.encode(td)
        assert cond["pad_noise"].shape == (2, 6, 5 - A)
        x, t = torch.randn(2, 6, A), torch.tensor([0.8, 0.3])
        with DenoiseSpy(policy.model) as spy:
            v = frozen.velocity(x, t, cond)
        x_t, timestep = spy.calls[0]
        torch.testing.assert_close(x_t[..., :A], x)
        torch.testing.assert_close(x_t[..., A:], t[:, None, None] * cond["pad_noise"])
        assert v.shape == (2, 6, A)

    def test_encode_reads_embed_image_tokens(self, family):
        policy = make_flow(family)
        frozen = LeRobotFlowAdapter(policy)
        td = flow_inputs(batch=2)
        tokens = frozen.encode(td)["tokens"]
        assert tokens.shape == (2, 2, V_GRID, V_GRID, D)  # two cameras, 4x4 patch grid
        top = policy.model.backbone.embed_image(td["observation", "image", "top"] * 2 - 1)
        torch.testing.assert_close(tokens[:, 0], top.reshape(2, V_GRID, V_GRID, D))
        assert "embed_image" not in vars(policy.model.backbone)  # interception undone
        assert "denoise_step" not in vars(policy.model)

    def test_rts_with_empty_memory_is_the_base_sampler(self, family):
        policy = make_flow(family)
        before = parameter_hash(policy)
        frozen = LeRobotFlowAdapter(policy)
        td = flow_inputs(batch=2)
        key_dim = 2 * (V_GRID // 2) ** 2 * D
        rts = RetrieveThenSteerPolicy(frozen, SuccessMemory(key_dim, 6, A))
        noise = torch.randn(2, 6, A, generator=torch.Generator().manual_seed(4))
        out = rts(td.clone().set(("rts", "noise"), noise))
        torch.testing.assert_close(out["vla_action", "chunk"], lerobot_sample(policy, td, noise.clone()),
                                   rtol=1e-5, atol=1e-6)
        assert out["rts", "key"].shape == (2, key_dim)
        assert parameter_hash(policy) == before

    def test_missing_input_names_the_key(self, family):
        frozen = LeRobotFlowAdapter(make_flow(family))
        td = flow_inputs(batch=1).exclude(("observation", "language", "tokens"))
        with pytest.raises(KeyError, match="observation.language.tokens"):
            frozen.encode(td)


def test_flow_adapter_rejects_non_flow_policies():
    with pytest.raises(TypeError, match="LeRobotDiffusionAdapter"):
        LeRobotFlowAdapter(make_dp())


def test_pi0_backbone_needs_patched_transformers():
    """Documents why pi0 / pi0.5 are not built here: PyPI's transformers lacks LeRobot's patch."""
    try:
        from transformers.models.siglip import check  # noqa: F401
    except ImportError:
        pass
    else:
        pytest.skip("the patched transformers is installed")
    from transformers.models.gemma import modeling_gemma
    assert not hasattr(modeling_gemma, "_gated_residual")  # used by PI0Pytorch's layers
