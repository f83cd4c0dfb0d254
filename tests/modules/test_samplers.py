"""Samplers: Euler / DDPM / DDIM recursions checked by hand, against TorchRL, and the baselines."""

import math
from fractions import Fraction

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import InteractionType, set_interaction_type
from torchrl.modules import DiffusionActor, FlowMatchingPolicy

from rts_torchrl.modules import (
    SAMPLERS,
    BestOfNSampler,
    DDIMSampler,
    DDPMSampler,
    DirectReplay,
    EulerRun,
    FlowEulerSampler,
    OutputInterpolation,
    PriorGuidedDDIMSampler,
    PriorGuidedDDPMSampler,
    PriorGuidedFlowSampler,
    make_sampler,
)
from rts_torchrl.policies import DiffusionActorAdapter, FlowMatchingPolicyAdapter, GenerativePolicy

F64 = torch.float64
H, A = 3, 2


class LinearFlow(GenerativePolicy):
    """v(x, t) = x - c: an Euler step maps x - c to (1 - dt)(x - c). Records every call's t."""

    kind = "flow"

    def __init__(self, target, num_steps):
        super().__init__()
        self.chunk_size, self.action_dim = target.shape
        self.num_steps = num_steps
        self.register_buffer("target", target)
        self.times = []

    def encode(self, td):
        b = td.batch_size[0]
        return TensorDict(
            {"c": self.target.expand(b, *self.target.shape), "tokens": torch.zeros(b, 1, 1, 1, 1)},
            batch_size=[b],
        )

    def velocity(self, x, t, cond):
        self.times.append(t.clone())
        return x - cond["c"]


class ZeroNoise(GenerativePolicy):
    """A diffusion policy that predicts zero noise; records the timesteps it is asked for."""

    kind = "diffusion"

    def __init__(self, num_train=20, num_steps=5):
        super().__init__()
        self.chunk_size, self.action_dim, self.num_steps = H, A, num_steps
        betas = torch.linspace(1e-4, 0.02, num_train, dtype=F64)
        self.register_buffer("abar", torch.cumprod(1 - betas, 0))
        self.steps = []

    @property
    def alphas_cumprod(self):
        return self.abar

    def encode(self, td):
        b = td.batch_size[0]
        return TensorDict({"tokens": torch.zeros(b, 1, 1, 1, 1)}, batch_size=[b])

    def denoise(self, x, n, cond):
        self.steps.append(n.clone())
        return torch.zeros_like(x)


def empty_cond(policy, batch):
    return policy.encode(TensorDict({}, batch_size=[batch]))


def hand_euler(x0, c, dts):
    scale = 1.0
    for dt in dts:
        scale *= 1.0 - dt
    return c + scale * (x0 - c)


def flow_dts(t0, n):
    """The base step 1/N from t0 down, the last one shortened to end exactly at 0."""
    k = math.ceil(Fraction(str(t0)) * n)
    return [min(t0 - i / n, 1.0 / n) for i in range(k)]


def mlp_flow(obs_dim=4, num_steps=8, seed=0, **kwargs):
    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(obs_dim + H * A + 1, 32), torch.nn.Tanh(),
                              torch.nn.Linear(32, H * A))
    actor = FlowMatchingPolicy(net, action_dim=H * A, num_steps=num_steps, **kwargs)
    return actor, FlowMatchingPolicyAdapter(actor, H, A)


def mlp_diffusion(obs_dim=4, num_steps=20, seed=0):
    torch.manual_seed(seed)
    actor = DiffusionActor(action_dim=H * A, obs_dim=obs_dim, num_steps=num_steps)
    return actor, DiffusionActorAdapter(actor, H, A)


class TestFlowEuler:
    @pytest.mark.parametrize("n", [1, 4, 10])
    def test_linear_velocity_by_hand(self, n):
        c = torch.tensor([[1.0, -2.0], [0.5, 0.0], [3.0, 1.0]], dtype=F64)
        policy = LinearFlow(c, num_steps=n)
        noise = torch.randn(2, H, A, dtype=F64)
        out = FlowEulerSampler()(policy, empty_cond(policy, 2), noise)
        # x_0 = c + (1 - 1/N)^N (eps - c)
        torch.testing.assert_close(out, c + (1 - 1 / n) ** n * (noise - c))
        assert len(policy.times) == n
        for k, t in enumerate(policy.times):
            torch.testing.assert_close(t, torch.full((2,), (n - k) / n, dtype=F64))

    def test_equals_torchrl_flow_matching_policy(self):
        actor, policy = mlp_flow(num_steps=7)
        obs = torch.randn(5, 4)
        noise = torch.randn(5, H, A)
        ref = actor(TensorDict(observation=obs, noise=noise.reshape(5, -1), batch_size=[5]))["action"]
        cond = policy.encode(TensorDict(observation=obs, batch_size=[5]))
        out = policy.unnormalize(FlowEulerSampler()(policy, cond, noise))
        torch.testing.assert_close(out, ref.reshape(5, H, A), rtol=1e-5, atol=1e-5)

    def test_ignores_prior(self):
        _, policy = mlp_flow()
        cond = policy.encode(TensorDict(observation=torch.randn(2, 4), batch_size=[2]))
        noise = torch.randn(2, H, A)
        base = FlowEulerSampler()(policy, cond, noise)
        out = FlowEulerSampler()(policy, cond, noise, prior=torch.ones(2, H, A),
                                 t0=torch.full((2,), 0.3), has_prior=torch.ones(2, dtype=torch.bool))
        assert torch.equal(out, base)


class TestPriorGuidedFlow:
    @pytest.mark.parametrize("n", [1, 7, 10])
    @pytest.mark.parametrize("t0", [0.05, 0.1, 0.3, 0.55, 0.999, 1.0])
    def test_velocity_calls_and_hand_value(self, t0, n):
        c = torch.tensor([[1.0, -2.0], [0.5, 0.0], [3.0, 1.0]], dtype=F64)
        policy = LinearFlow(c, num_steps=n)
        noise = torch.randn(1, H, A, dtype=F64)
        prior = torch.randn(1, H, A, dtype=F64)
        out = PriorGuidedFlowSampler()(
            policy, empty_cond(policy, 1), noise, prior=prior,
            t0=torch.tensor([t0], dtype=F64), has_prior=torch.tensor([True]),
        )
        dts = flow_dts(t0, n)
        assert len(policy.times) == len(dts) == math.ceil(Fraction(str(t0)) * n)
        # times t0, t0 - 1/N, ...; the last step is shortened so that it lands on t = 0
        for k, t in enumerate(policy.times):
            assert t.item() == pytest.approx(t0 - k / n, abs=1e-12)
        assert sum(dts) == pytest.approx(t0, abs=1e-12)
        x0 = (1 - t0) * prior + t0 * noise
        torch.testing.assert_close(out, hand_euler(x0, c, dts), rtol=1e-10, atol=1e-10)

    def test_per_element_t0(self):
        c = torch.tensor([[1.0, -2.0], [0.5, 0.0], [3.0, 1.0]], dtype=F64)
        policy = LinearFlow(c, num_steps=10)
        t0 = torch.tensor([1.0, 0.55, 0.3, 0.05], dtype=F64)
        noise = torch.randn(4, H, A, dtype=F64)
        prior = torch.randn(4, H, A, dtype=F64)
        out = PriorGuidedFlowSampler()(policy, empty_cond(policy, 4), noise, prior=prior, t0=t0,
                                       has_prior=torch.ones(4, dtype=torch.bool))
        assert len(policy.times) == 10  # the longest row sets the number of calls
        for b in range(4):
            t = t0[b].item()
            x0 = (1 - t) * prior[b] + t * noise[b]
            torch.testing.assert_close(out[b], hand_euler(x0, c, flow_dts(t, 10)), rtol=1e-10,
                                       atol=1e-10)

    def test_t0_zero_returns_the_prior(self):
        c = torch.ones(H, A, dtype=F64)
        policy = LinearFlow(c, num_steps=10)
        prior = torch.randn(2, H, A, dtype=F64)
        out = PriorGuidedFlowSampler()(policy, empty_cond(policy, 2), torch.randn(2, H, A, dtype=F64),
                                       prior=prior, t0=torch.zeros(2, dtype=F64),
                                       has_prior=torch.ones(2, dtype=torch.bool))
        torch.testing.assert_close(out, prior)

    def test_rows_without_prior_are_bit_identical_to_base(self):
        _, policy = mlp_flow(num_steps=10)
        obs = torch.randn(6, 4)
        cond = policy.encode(TensorDict(observation=obs, batch_size=[6]))
        noise = torch.randn(6, H, A)
        has = torch.tensor([True, False, True, False, False, True])
        t0 = torch.tensor([0.35, 0.2, 0.7, 0.9, 0.05, 0.51])
        base = FlowEulerSampler()(policy, cond, noise)
        out = PriorGuidedFlowSampler()(policy, cond, noise, prior=torch.randn(6, H, A), t0=t0,
                                       has_prior=has)
        assert torch.equal(out[~has], base[~has])
        assert not torch.allclose(out[has], base[has])
        # and with no row having a prior, the whole batch is the base sampler's
        none = PriorGuidedFlowSampler()(policy, cond, noise, prior=torch.randn(6, H, A), t0=t0,
                                        has_prior=torch.zeros(6, dtype=torch.bool))
        assert torch.equal(none, base)
        assert torch.equal(PriorGuidedFlowSampler()(policy, cond, noise), base)


class TestDDPM:
    def test_deterministic_equals_torchrl_diffusion_actor(self):
        actor, policy = mlp_diffusion(num_steps=20)
        obs = torch.randn(5, 4)
        with set_interaction_type(InteractionType.DETERMINISTIC):
            ref = actor(TensorDict(observation=obs, batch_size=[5]))["action"]
        cond = policy.encode(TensorDict(observation=obs, batch_size=[5]))
        out = DDPMSampler(stochastic=False)(policy, cond, torch.zeros(5, H, A))
        torch.testing.assert_close(out, ref.reshape(5, H, A), rtol=1e-5, atol=1e-5)
        assert ref.abs().max() > 1e-2  # not a trivially zero comparison

    def test_deterministic_chain_by_hand(self):
        policy = ZeroNoise(num_train=20)
        noise = torch.randn(2, H, A, dtype=F64)
        out = DDPMSampler(stochastic=False)(policy, empty_cond(policy, 2), noise)
        # eps = 0: x_{n-1} = x_n / sqrt(alpha_n), so x_0 = x_T / sqrt(abar_{T-1})
        torch.testing.assert_close(out, noise / policy.abar[-1].sqrt())
        assert [int(s[0]) for s in policy.steps] == list(range(19, -1, -1))

    def test_stochastic_chain_by_hand(self):
        policy = ZeroNoise(num_train=6)
        noise = torch.randn(2, H, A, dtype=F64)
        out = DDPMSampler(generator=torch.Generator().manual_seed(7))(
            policy, empty_cond(policy, 2), noise)
        abar = policy.abar
        alphas = abar / torch.cat([abar.new_ones(1), abar[:-1]])
        gen = torch.Generator().manual_seed(7)
        x = noise.clone()
        for n in range(5, -1, -1):
            x = x / alphas[n].sqrt()
            if n > 0:  # sigma_n^2 = beta_n, no noise on the last step
                x = x + (1 - alphas[n]).sqrt() * torch.randn(x.shape, generator=gen, dtype=F64)
        torch.testing.assert_close(out, x)

    @pytest.mark.parametrize(
        "t0, n0", [(0.99, 19), (0.5, 9), (0.33, 6), (0.02, 0), (0.001, 0), (0.26, 4)]
    )
    def test_prior_guided_start_index(self, t0, n0):
        policy = ZeroNoise(num_train=20)
        assert DDPMSampler.start_index(torch.tensor([t0], dtype=F64), 20).item() == n0
        assert n0 == max(0, round(t0 * 20) - 1)
        prior = torch.randn(1, H, A, dtype=F64)
        noise = torch.randn(1, H, A, dtype=F64)
        out = PriorGuidedDDPMSampler(stochastic=False)(
            policy, empty_cond(policy, 1), noise, prior=prior, t0=torch.tensor([t0], dtype=F64),
            has_prior=torch.tensor([True]),
        )
        assert [int(s[0]) for s in policy.steps] == list(range(n0, -1, -1))
        # x_{n0} = sqrt(abar) prior + sqrt(1 - abar) eps, then x_0 = x_{n0} / sqrt(abar_{n0})
        ab = policy.abar[n0]
        torch.testing.assert_close(out, prior + ((1 - ab) / ab).sqrt() * noise)

    def test_tiny_t0_with_zero_noise_policy_returns_the_prior(self):
        torch.manual_seed(0)
        score = torch.nn.Linear(H * A + 4 + 1, H * A)
        torch.nn.init.zeros_(score.weight)
        torch.nn.init.zeros_(score.bias)
        actor = DiffusionActor(action_dim=H * A, score_network=score, num_steps=50)
        policy = DiffusionActorAdapter(actor, H, A)
        cond = policy.encode(TensorDict(observation=torch.randn(3, 4), batch_size=[3]))
        prior = torch.randn(3, H, A)
        noise = torch.randn(3, H, A)
        out = PriorGuidedDDPMSampler()(policy, cond, noise, prior=prior,
                                       t0=torch.full((3,), 1e-4), has_prior=torch.ones(3).bool())
        beta0 = 1e-4
        # only the last step, with no added noise: prior + sqrt(beta_0 / (1 - beta_0)) eps
        torch.testing.assert_close(out, prior + math.sqrt(beta0 / (1 - beta0)) * noise)
        torch.testing.assert_close(out, prior, atol=0.05, rtol=0)

    @pytest.mark.parametrize("sampler", [PriorGuidedDDIMSampler(), PriorGuidedDDPMSampler()])
    def test_t0_one_is_the_base_chain_bit_for_bit(self, sampler):
        # n0 = T: no guidance, whatever the prior (the flow sampler's x_1 is the noise too)
        _, policy = mlp_diffusion(num_steps=20)
        cond = policy.encode(TensorDict(observation=torch.randn(3, 4), batch_size=[3]))
        noise = torch.randn(3, H, A)
        base = (DDIMSampler() if isinstance(sampler, DDIMSampler) else DDPMSampler(stochastic=False))
        if isinstance(sampler, DDPMSampler):
            sampler = PriorGuidedDDPMSampler(stochastic=False)
        out = sampler(policy, cond, noise, prior=torch.randn(3, H, A), t0=torch.ones(3),
                      has_prior=torch.ones(3, dtype=torch.bool))
        assert torch.equal(out, base(policy, cond, noise))

    def test_rows_without_prior_are_bit_identical_to_base(self):
        _, policy = mlp_diffusion(num_steps=20)
        cond = policy.encode(TensorDict(observation=torch.randn(4, 4), batch_size=[4]))
        noise = torch.randn(4, H, A)
        has = torch.tensor([False, True, False, True])
        base = DDPMSampler(stochastic=False)(policy, cond, noise)
        out = PriorGuidedDDPMSampler(stochastic=False)(
            policy, cond, noise, prior=torch.randn(4, H, A), t0=torch.full((4,), 0.4), has_prior=has)
        assert torch.equal(out[~has], base[~has])

    def test_stochastic_chain_noise_is_the_decisions_and_shared_with_the_base(self):

        _, policy = mlp_diffusion(num_steps=20)
        cond = policy.encode(TensorDict(observation=torch.randn(4, 4), batch_size=[4]))
        noise = torch.randn(4, H, A)
        base = DDPMSampler()(policy, cond, noise)
        # a function of the noise: the same call again, and each row alone, give the same chunk
        assert torch.equal(DDPMSampler()(policy, cond, noise), base)
        # (close, not equal: the network's matmuls round differently at another batch size)
        torch.testing.assert_close(DDPMSampler()(policy, cond[2:3], noise[2:3])[0], base[2])
        assert not torch.equal(DDPMSampler()(policy, cond, torch.randn(4, H, A)), base)
        # a stochastic guided call: rows without a prior are the base chain bit for bit
        has = torch.tensor([False, True, False, True])
        out = PriorGuidedDDPMSampler()(policy, cond, noise, prior=torch.randn(4, H, A),
                                       t0=torch.full((4,), 0.4), has_prior=has)
        assert torch.equal(out[~has], base[~has])

    def test_a_guided_chain_adds_the_base_chains_noise_at_each_step(self):
        from rts_torchrl.modules.samplers import chain_noise

        policy = ZeroNoise(num_train=20)
        noise, prior = torch.randn(1, H, A, dtype=F64), torch.randn(1, H, A, dtype=F64)
        out = PriorGuidedDDPMSampler()(policy, empty_cond(policy, 1), noise, prior=prior,
                                       t0=torch.tensor([0.5], dtype=F64), has_prior=torch.tensor([True]))
        abar = policy.abar
        alphas = abar / torch.cat([abar.new_ones(1), abar[:-1]])
        z = chain_noise(noise, 20)
        x = abar[9].sqrt() * prior + (1 - abar[9]).sqrt() * noise  # n0 = round(0.5 * 20) - 1
        for n in range(9, -1, -1):  # eps = 0: x_{n-1} = x_n / sqrt(alpha_n) + sigma_n z_n
            x = x / alphas[n].sqrt()
            if n > 0:
                x = x + (1 - alphas[n]).sqrt() * z[:, n]
        torch.testing.assert_close(out, x)


class TestDDIM:
    def test_grid_and_chain_by_hand(self):
        policy = ZeroNoise(num_train=20, num_steps=5)
        noise = torch.randn(2, H, A, dtype=F64)
        sampler = DDIMSampler()
        assert sampler.grid(20, 5).tolist() == [0, 4, 8, 12, 16]
        assert DDIMSampler(num_inference_steps=3).grid(10, 5).tolist() == [0, 3, 6]
        assert DDIMSampler(num_inference_steps=50).grid(10, 5).tolist() == list(range(10))
        out = sampler(policy, empty_cond(policy, 2), noise)
        assert [int(s[0]) for s in policy.steps] == [16, 12, 8, 4, 0]
        # eps = 0: x0_hat = x / sqrt(abar_tau), carried to sqrt(abar_tau') x0_hat; the last
        # step ends at abar = 1, so the result is x_T / sqrt(abar_16)
        torch.testing.assert_close(out, noise / policy.abar[16].sqrt())

    @pytest.mark.parametrize("t0, start_n", [(0.5, 8), (0.1, 0), (0.3, 4), (0.99, 16), (0.7, 12)])
    def test_prior_guided_start(self, t0, start_n):
        policy = ZeroNoise(num_train=20, num_steps=5)
        prior = torch.randn(1, H, A, dtype=F64)
        noise = torch.randn(1, H, A, dtype=F64)
        out = PriorGuidedDDIMSampler()(policy, empty_cond(policy, 1), noise, prior=prior,
                                       t0=torch.tensor([t0], dtype=F64),
                                       has_prior=torch.tensor([True]))
        # the grid step closest to n0 = round(t0 T) - 1, then down the grid
        assert [int(s[0]) for s in policy.steps] == list(range(start_n, -1, -4))
        ab = policy.abar[start_n]
        torch.testing.assert_close(out, prior + ((1 - ab) / ab).sqrt() * noise)

    def test_rows_without_prior_are_bit_identical_to_base(self):
        _, policy = mlp_diffusion(num_steps=20)
        cond = policy.encode(TensorDict(observation=torch.randn(4, 4), batch_size=[4]))
        noise = torch.randn(4, H, A)
        has = torch.tensor([True, False, False, True])
        base = DDIMSampler()(policy, cond, noise)
        out = PriorGuidedDDIMSampler()(policy, cond, noise, prior=torch.randn(4, H, A),
                                       t0=torch.tensor([0.2, 0.5, 0.5, 0.9]), has_prior=has)
        assert torch.equal(out[~has], base[~has])
        assert torch.equal(PriorGuidedDDIMSampler()(policy, cond, noise), base)

    def test_invalid_steps(self):
        with pytest.raises(ValueError, match="num_inference_steps"):
            DDIMSampler(num_inference_steps=0)


class TestDDIMFirstEstimate:
    """``first_estimate`` / ``first_eps``: the top grid step evaluated once, reused."""

    def test_reuse_is_bit_for_bit_with_one_call_less(self):
        _, policy = mlp_diffusion(num_steps=20)
        cond = policy.encode(TensorDict(observation=torch.randn(4, 4), batch_size=[4]))
        noise = torch.randn(4, H, A)
        sampler = PriorGuidedDDIMSampler()
        eps, x0 = sampler.first_estimate(policy, cond, noise)
        abar = policy.alphas_cumprod.double()[18]
        torch.testing.assert_close(
            x0, ((noise - (1 - abar).sqrt() * policy.denoise(noise, torch.full((4,), 18), cond))
                 / abar.sqrt()).float())
        assert torch.equal(sampler(policy, cond, noise, first_eps=eps), DDIMSampler()(policy, cond, noise))
        has = torch.tensor([True, False, True, False])
        kwargs = dict(prior=torch.randn(4, H, A), t0=torch.tensor([0.3, 1.0, 0.95, 1.0]), has_prior=has)
        assert torch.equal(sampler(policy, cond, noise, first_eps=eps, **kwargs),
                           sampler(policy, cond, noise, **kwargs))

    def test_evaluations(self):
        policy = ZeroNoise(num_train=20, num_steps=5)
        noise = torch.randn(1, H, A, dtype=F64)
        eps, x0 = DDIMSampler().first_estimate(policy, empty_cond(policy, 1), noise)
        torch.testing.assert_close(x0, noise / policy.abar[16].sqrt())  # eps = 0
        policy.steps.clear()
        DDIMSampler()(policy, empty_cond(policy, 1), noise, first_eps=eps)
        assert [int(s[0]) for s in policy.steps] == [12, 8, 4, 0]

    @pytest.mark.parametrize("t0, steps", [(1.0, 5), (0.7, 4), (0.5, 3), (0.1, 1)])
    def test_start_steps_is_the_chains_length(self, t0, steps):
        policy = ZeroNoise(num_train=20, num_steps=5)
        sampler = PriorGuidedDDIMSampler()
        assert sampler.start_steps(torch.tensor([t0]), 20, 5).item() == steps
        sampler(policy, empty_cond(policy, 1), torch.randn(1, H, A, dtype=F64),
                prior=torch.zeros(1, H, A, dtype=F64), t0=torch.tensor([t0], dtype=F64),
                has_prior=torch.tensor([True]))
        assert len(policy.steps) == steps


class TestBaselines:
    def setup_method(self):
        _, self.policy = mlp_flow(num_steps=6)
        self.cond = self.policy.encode(TensorDict(observation=torch.randn(3, 4), batch_size=[3]))
        self.noise = torch.randn(3, H, A)
        self.prior = torch.randn(3, H, A)
        self.has = torch.tensor([True, False, True])
        self.base = FlowEulerSampler()(self.policy, self.cond, self.noise)

    def test_direct_replay(self):
        out = DirectReplay(FlowEulerSampler())(self.policy, self.cond, self.noise, prior=self.prior,
                                               t0=torch.full((3,), 0.4), has_prior=self.has)
        assert torch.equal(out[self.has], self.prior[self.has])
        assert torch.equal(out[~self.has], self.base[~self.has])

    @pytest.mark.parametrize("lam", [0.0, 0.3, 1.0])
    def test_output_interpolation(self, lam):
        out = OutputInterpolation(FlowEulerSampler(), lam=lam)(
            self.policy, self.cond, self.noise, prior=self.prior, t0=torch.full((3,), 0.4),
            has_prior=self.has)
        expected = lam * self.prior + (1 - lam) * self.base
        torch.testing.assert_close(out[self.has], expected[self.has])
        assert torch.equal(out[~self.has], self.base[~self.has])

    def test_interpolation_lambda_range(self):
        with pytest.raises(ValueError, match="lam"):
            OutputInterpolation(FlowEulerSampler(), lam=1.5)

    def test_without_prior_both_are_the_base(self):
        for sampler in (DirectReplay(FlowEulerSampler()), OutputInterpolation(FlowEulerSampler())):
            assert torch.equal(sampler(self.policy, self.cond, self.noise), self.base)


class TestBestOfN:
    """N base-sampler chunks, the verifier's best; the base sampler where there is no verdict."""

    def setup_method(self):
        _, self.policy = mlp_flow(num_steps=6)
        self.cond = self.policy.encode(TensorDict(observation=torch.randn(3, 4), batch_size=[3]))
        self.noise = torch.randn(3, H, A)
        self.has = torch.tensor([True, False, True])
        self.base = FlowEulerSampler()(self.policy, self.cond, self.noise)

    def samples(self, sampler):
        """The N chunks the sampler chooses from, each the base sampler on its noise."""
        noises = sampler.noises(self.noise)
        return torch.stack([FlowEulerSampler()(self.policy, self.cond, z) for z in noises])

    def test_no_verdict_is_the_base_sampler_bit_for_bit(self):
        sampler = BestOfNSampler(FlowEulerSampler(), num_samples=5)
        for has in (None, torch.zeros(3, dtype=torch.bool)):
            out = sampler(self.policy, self.cond, self.noise, has_prior=has)
            assert torch.equal(out, self.base)
        one = BestOfNSampler(FlowEulerSampler(), num_samples=1)
        out = one(self.policy, self.cond, self.noise, has_prior=self.has,
                  candidates=torch.randn(3, 2, H, A), weights=torch.ones(3, 2))
        assert torch.equal(out, self.base)

    def test_density_verifier_picks_the_sample_nearest_the_weighted_candidates(self):
        sampler = BestOfNSampler(FlowEulerSampler(), num_samples=6, bandwidth=0.2)
        samples = self.samples(sampler)  # [6, 3, H, A]
        # row 0's only weighted candidate is (a copy of) sample 4, row 2's is sample 2
        cands = torch.randn(3, 2, H, A)
        cands[0, 0], cands[2, 1] = samples[4, 0], samples[2, 2]
        weights = torch.tensor([[1.0, 0.0], [0.0, 0.0], [0.0, 1.0]])
        out = sampler(self.policy, self.cond, self.noise, has_prior=self.has, candidates=cands,
                      weights=weights)
        torch.testing.assert_close(out[0], samples[4, 0])
        torch.testing.assert_close(out[2], samples[2, 2])
        assert torch.equal(out[1], self.base[1])  # no verdict: sample 0, the base chunk

    def test_density_score_is_the_weighted_kernel_sum(self):
        x = torch.randn(4, 2, H, A)
        c, w = torch.randn(2, 3, H, A), torch.tensor([[0.2, 0.8, 0.0], [0.5, 0.25, 0.25]])
        got = BestOfNSampler.scores(x, c, w, bandwidth=0.3)
        for j in range(4):
            for b in range(2):
                dens = sum(float(w[b, k]) * math.exp(-float(((x[j, b] - c[b, k]) ** 2).mean())
                                                     / (2 * 0.09)) for k in range(3))
                assert math.isclose(float(got[j, b]), math.log(dens), rel_tol=1e-5)

    def test_prior_verifier_picks_the_sample_nearest_the_prior(self):
        sampler = BestOfNSampler(FlowEulerSampler(), num_samples=4, verifier="prior")
        samples = self.samples(sampler)
        prior = samples[3] + 1e-3
        out = sampler(self.policy, self.cond, self.noise, prior=prior, has_prior=self.has)
        torch.testing.assert_close(out[self.has], samples[3][self.has])

    def test_the_extra_noises_are_a_function_of_the_decision_noise(self):
        sampler = BestOfNSampler(FlowEulerSampler(), num_samples=3)
        a, b = sampler.noises(self.noise), sampler.noises(self.noise.clone())
        assert torch.equal(a, b) and torch.equal(a[0], self.noise)
        assert not torch.equal(a[1], a[2])
        assert not torch.equal(sampler.noises(self.noise + 1)[1], a[1])

    def test_settings_are_checked(self):
        for kwargs, message in (({"num_samples": 0}, "num_samples"), ({"verifier": "critic"},
                                "verifier must be one of"), ({"bandwidth": 0}, "bandwidth")):
            with pytest.raises(ValueError, match=message):
                BestOfNSampler(FlowEulerSampler(), **kwargs)
        with pytest.raises(ValueError, match="a base sampler"):
            BestOfNSampler(PriorGuidedFlowSampler())
        with pytest.raises(ValueError, match="needs the candidates"):
            BestOfNSampler(FlowEulerSampler())(self.policy, self.cond, self.noise,
                                               has_prior=self.has)
        built = make_sampler("best_of_n", kind="diffusion", num_samples=3)
        assert isinstance(built.base, DDIMSampler) and built.num_samples == 3


class TestRegistry:
    def test_unknown_name_lists_valid(self):
        with pytest.raises(ValueError, match="Unknown sampler") as info:
            make_sampler("euler_maruyama")
        for name in SAMPLERS:
            assert name in str(info.value)

    def test_builds_each(self):
        assert isinstance(make_sampler("prior_guided_flow"), PriorGuidedFlowSampler)
        assert make_sampler("ddpm", stochastic=False).stochastic is False
        replay = make_sampler("direct_replay", kind="diffusion")
        assert isinstance(replay, DirectReplay) and isinstance(replay.base, DDIMSampler)
        assert replay.kind == "diffusion"
        mix = make_sampler("output_interpolation", base="ddpm", kind="diffusion", lam=0.2)
        assert isinstance(mix.base, DDPMSampler) and mix.lam == 0.2
        with pytest.raises(ValueError, match="kind"):
            make_sampler("direct_replay", kind="autoregressive")

    @pytest.mark.parametrize("name", ["flow_euler", "prior_guided_flow", "direct_replay"])
    def test_flow_sampler_on_diffusion_policy(self, name):
        _, policy = mlp_diffusion(num_steps=5)
        cond = policy.encode(TensorDict(observation=torch.randn(1, 4), batch_size=[1]))
        with pytest.raises(ValueError, match="diffusion") as info:
            make_sampler(name)(policy, cond, torch.randn(1, H, A))
        assert "prior_guided_ddim" in str(info.value)

    @pytest.mark.parametrize("name", ["ddpm", "prior_guided_ddim"])
    def test_diffusion_sampler_on_flow_policy(self, name):
        _, policy = mlp_flow()
        cond = policy.encode(TensorDict(observation=torch.randn(1, 4), batch_size=[1]))
        with pytest.raises(ValueError, match="flow"):
            make_sampler(name)(policy, cond, torch.randn(1, H, A))


class TestEulerRun:
    """``FlowEulerSampler.start``: the integration an iteration at a time, and a base run
    handed to the samplers (``base_run``) finished or dropped."""

    @pytest.mark.parametrize("with_first", [False, True])
    def test_stepped_to_the_end_is_integrate_bit_for_bit(self, with_first):
        _, policy = mlp_flow(num_steps=10)
        cond = policy.encode(TensorDict(observation=torch.randn(4, 4), batch_size=[4]))
        noise = torch.randn(4, H, A)
        t0 = torch.tensor([1.0, 0.35, 0.7, 1.0])
        first = policy.velocity(noise, torch.ones(4), cond) if with_first else None
        run = FlowEulerSampler.start(policy, cond, noise, t0, first_velocity=first)
        assert isinstance(run, EulerRun)
        assert (run.iterations, run.total, run.done) == (0, 10, False)
        for _ in range(3):
            run.step()
        assert run.iterations == 3 and not run.done
        out = run.finish()
        assert run.done and run.iterations == 10 and out is run.x
        run.step()  # nothing left: a no-op
        assert run.iterations == 10 and torch.equal(run.x, out)
        assert torch.equal(out, FlowEulerSampler.integrate(policy, cond, noise, t0,
                                                           first_velocity=first))

    def test_a_base_run_is_finished_where_no_element_steers(self):
        c = torch.tensor([[1.0, -2.0], [0.5, 0.0], [3.0, 1.0]], dtype=F64)
        policy = LinearFlow(c, num_steps=10)
        noise = torch.randn(2, H, A, dtype=F64)
        cond = empty_cond(policy, 2)
        ones = torch.ones(2, dtype=F64)
        first = policy.velocity(noise, ones, cond)
        base = FlowEulerSampler()(policy, cond, noise, first_velocity=first)
        for sampler, kwargs in [
            (FlowEulerSampler(), {}),
            (PriorGuidedFlowSampler(), {}),  # no prior at all
            (PriorGuidedFlowSampler(), dict(prior=torch.randn(2, H, A, dtype=F64),
                                            t0=torch.tensor([0.3, 0.5], dtype=F64),
                                            has_prior=torch.tensor([False, False]))),
            # a prior at t0 = 1 starts from the noise itself: (1 - 1) a + 1 eps
            (PriorGuidedFlowSampler(), dict(prior=torch.randn(2, H, A, dtype=F64),
                                            t0=torch.tensor([1.0, 0.2], dtype=F64),
                                            has_prior=torch.tensor([True, False]))),
        ]:
            run = FlowEulerSampler.start(policy, cond, noise, ones, first_velocity=first)
            for _ in range(4):
                run.step()
            policy.times.clear()
            out = sampler(policy, cond, noise, first_velocity=first, base_run=run, **kwargs)
            assert torch.equal(out, base)
            # the 4 iterations taken (3 evaluations: the first is the given velocity) are not
            # taken again: 6 evaluations at t = 0.6 ... 0.1
            assert [round(float(t[0]), 6) for t in policy.times] == [0.6, 0.5, 0.4, 0.3, 0.2, 0.1]
            torch.testing.assert_close(out, hand_euler(noise, c, [0.1] * 10), rtol=1e-10,
                                       atol=1e-10)

    def test_a_negative_zero_of_the_noise_drops_the_run_at_t0_one(self):
        """A prior's start at t0 = 1 is (1 - 1) a + 1 eps: +0.0 where the noise holds -0.0
        and the prior is > 0. Where the velocity there is 0, the run from the noise keeps
        -0.0; the sampler drops it and the chunk is the one without a run, to the bit."""
        c = torch.tensor([[-0.0, 1.0], [0.5, -0.0], [2.0, 1.0]], dtype=F64)  # v = x - c = 0
        policy = LinearFlow(c, num_steps=4)
        noise = torch.randn(1, H, A, dtype=F64)
        noise[0, 0, 0] = noise[0, 1, 1] = -0.0
        cond = empty_cond(policy, 1)
        ones = torch.ones(1, dtype=F64)
        first = policy.velocity(noise, ones, cond)
        kwargs = dict(prior=torch.rand(1, H, A, dtype=F64) + 0.1, t0=ones.clone(),  # > 0
                      has_prior=torch.tensor([True]), first_velocity=first)
        ref = PriorGuidedFlowSampler()(policy, cond, noise, **kwargs)
        run = FlowEulerSampler.start(policy, cond, noise, ones, first_velocity=first)
        run.step()
        out = PriorGuidedFlowSampler()(policy, cond, noise, base_run=run, **kwargs)
        assert torch.signbit(ref[0, 0, 0]).item() is False  # the prior's start: +0.0
        assert torch.signbit(run.finish()[0, 0, 0]).item() is True  # the run's: -0.0
        assert torch.equal(out.view(torch.int64), ref.view(torch.int64))

    def test_a_base_run_is_dropped_where_an_element_steers(self):
        c = torch.tensor([[1.0, -2.0], [0.5, 0.0], [3.0, 1.0]], dtype=F64)
        policy = LinearFlow(c, num_steps=10)
        noise, prior = torch.randn(2, H, A, dtype=F64), torch.randn(2, H, A, dtype=F64)
        cond = empty_cond(policy, 2)
        ones = torch.ones(2, dtype=F64)
        first = policy.velocity(noise, ones, cond)
        kwargs = dict(prior=prior, t0=torch.tensor([0.4, 1.0], dtype=F64),
                      has_prior=torch.tensor([True, False]))
        ref = PriorGuidedFlowSampler()(policy, cond, noise, first_velocity=first, **kwargs)
        run = FlowEulerSampler.start(policy, cond, noise, ones, first_velocity=first)
        for _ in range(4):
            run.step()
        policy.times.clear()
        out = PriorGuidedFlowSampler()(policy, cond, noise, first_velocity=first, base_run=run,
                                       **kwargs)
        assert torch.equal(out, ref)
        assert len(policy.times) == 9  # integrated from the start: the run's steps are dropped
        x0 = (0.6 * prior[0] + 0.4 * noise[0])
        torch.testing.assert_close(out[0], hand_euler(x0, c, flow_dts(0.4, 10)), rtol=1e-10,
                                   atol=1e-10)
        # a NaN prior still fails as without a run
        with pytest.raises(ValueError, match="prior"):
            PriorGuidedFlowSampler()(policy, cond, noise, first_velocity=first, base_run=run,
                                     **{**kwargs, "prior": torch.full_like(prior, float("nan"))})


class TestFirstVelocityReuse:
    """``first_velocity``: rows starting at t = 1 take their first step from it."""

    def test_reused_first_step_is_the_base_sampler_bit_for_bit_with_one_call_less(self):
        _, policy = mlp_flow(num_steps=10)
        obs = torch.randn(5, 4)
        cond = policy.encode(TensorDict(observation=obs, batch_size=[5]))
        noise = torch.randn(5, H, A)
        base = FlowEulerSampler()(policy, cond, noise)
        first = policy.velocity(noise, torch.ones(5), cond)
        assert torch.equal(FlowEulerSampler()(policy, cond, noise, first_velocity=first), base)
        # mixed batch: the rows without a prior still match the base sampler exactly
        has = torch.tensor([True, False, False, True, False])
        t0 = torch.tensor([0.4, 1.0, 1.0, 0.7, 1.0])
        prior = torch.randn(5, H, A)
        out = PriorGuidedFlowSampler()(policy, cond, noise, prior=prior, t0=t0, has_prior=has,
                                       first_velocity=first)
        ref = PriorGuidedFlowSampler()(policy, cond, noise, prior=prior, t0=t0, has_prior=has)
        assert torch.equal(out[~has], base[~has])
        assert torch.equal(out, ref)

    def test_velocity_calls(self):
        c = torch.tensor([[1.0, -2.0], [0.5, 0.0], [3.0, 1.0]], dtype=F64)
        policy = LinearFlow(c, num_steps=10)
        noise = torch.randn(1, H, A, dtype=F64)
        first = policy.velocity(noise, torch.ones(1, dtype=F64), empty_cond(policy, 1))
        policy.times.clear()
        out = FlowEulerSampler()(policy, empty_cond(policy, 1), noise, first_velocity=first)
        # 9 evaluations at t = 0.9 ... 0.1 after the given one at t = 1
        assert len(policy.times) == 9
        for k, t in enumerate(policy.times):
            assert t.item() == pytest.approx(0.9 - k / 10, abs=1e-12)
        torch.testing.assert_close(out, hand_euler(noise, c, [0.1] * 10), rtol=1e-10, atol=1e-10)

    def test_wrong_shape_is_refused(self):
        policy = LinearFlow(torch.ones(H, A), num_steps=4)
        with pytest.raises(ValueError, match="first_velocity"):
            FlowEulerSampler()(policy, empty_cond(policy, 2), torch.randn(2, H, A),
                               first_velocity=torch.randn(1, H, A))

    def test_a_steered_row_near_t1_does_not_take_the_reused_velocity(self):
        # t0 = 0.95 takes ceil(9.5) = 10 steps like the base, but its first one is at t = 0.95
        _, policy = mlp_flow(num_steps=10)
        obs = torch.randn(2, 4)
        cond = policy.encode(TensorDict(observation=obs, batch_size=[2]))
        noise, prior = torch.randn(2, H, A), torch.randn(2, H, A)
        first = policy.velocity(noise, torch.ones(2), cond)
        kwargs = dict(prior=prior, t0=torch.tensor([0.95, 1.0]), has_prior=torch.tensor([True, False]))
        with_first = PriorGuidedFlowSampler()(policy, cond, noise, first_velocity=first, **kwargs)
        without = PriorGuidedFlowSampler()(policy, cond, noise, **kwargs)
        assert torch.equal(with_first, without)

    def test_a_mixed_batch_costs_the_base_samplers_evaluations(self):
        c = torch.tensor([[1.0, -2.0], [0.5, 0.0], [3.0, 1.0]], dtype=F64)
        policy = LinearFlow(c, num_steps=10)
        noise, prior = torch.randn(3, H, A, dtype=F64), torch.randn(3, H, A, dtype=F64)
        cond = empty_cond(policy, 3)
        first = policy.velocity(noise, torch.ones(3, dtype=F64), cond)
        policy.times.clear()
        t0 = torch.tensor([1.0, 0.4, 0.75], dtype=F64)
        out = PriorGuidedFlowSampler()(policy, cond, noise, prior=prior, t0=t0,
                                       has_prior=torch.tensor([False, True, True]),
                                       first_velocity=first)
        assert len(policy.times) == 9  # + the given first velocity: 10, as the base sampler
        # right-aligned: the t0 = 0.4 row's 4 steps are the last 4 iterations
        assert [round(float(t[1]), 6) for t in policy.times[-4:]] == [0.4, 0.3, 0.2, 0.1]
        x0 = torch.where(torch.tensor([False, True, True]).reshape(3, 1, 1),
                         (1 - t0).reshape(3, 1, 1) * prior + t0.reshape(3, 1, 1) * noise, noise)
        for b in range(3):
            torch.testing.assert_close(out[b], hand_euler(x0[b], c, flow_dts(t0[b].item(), 10)),
                                       rtol=1e-10, atol=1e-10)
