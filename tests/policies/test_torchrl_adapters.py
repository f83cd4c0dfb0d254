"""FlowMatchingPolicyAdapter / DiffusionActorAdapter against TorchRL's own actors."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import InteractionType, set_interaction_type
from torchrl.envs import InitTracker, TransformedEnv
from torchrl.envs.custom import ToyVLAEnv
from torchrl.modules import DiffusionActor, FlowMatchingPolicy, MultiStepActorWrapper

from rts_torchrl.memory import SuccessMemory
from rts_torchrl.modules import DDPMSampler, FlowEulerSampler, RetrieveThenSteerPolicy
from rts_torchrl.policies import DiffusionActorAdapter, FlowMatchingPolicyAdapter, GenerativePolicy

OBS, H, A = 4, 3, 2


def velocity_net(seed=0):
    torch.manual_seed(seed)
    return torch.nn.Sequential(torch.nn.Linear(OBS + H * A + 1, 32), torch.nn.Tanh(),
                               torch.nn.Linear(32, H * A))


class TestFlowAdapter:
    @pytest.mark.parametrize("num_steps", [1, 5, 10])
    @pytest.mark.parametrize("bounds", [(-1.0, 1.0), (-0.2, 0.3)])
    def test_base_sampler_equals_torchrl_policy(self, num_steps, bounds):
        low, high = bounds
        actor = FlowMatchingPolicy(velocity_net(), action_dim=H * A, num_steps=num_steps,
                                   low=low, high=high)
        policy = FlowMatchingPolicyAdapter(actor, H, A)
        gen = torch.Generator().manual_seed(1)
        obs = torch.randn(6, OBS, generator=gen)
        noise = torch.randn(6, H, A, generator=gen)
        ref = actor(TensorDict(observation=obs, noise=noise.reshape(6, -1), batch_size=[6]))
        cond = policy.encode(TensorDict(observation=obs, batch_size=[6]))
        out = policy.unnormalize(FlowEulerSampler()(policy, cond, noise))
        torch.testing.assert_close(out, ref["action"].reshape(6, H, A), rtol=1e-5, atol=1e-5)
        assert out.min() >= low and out.max() <= high

    def test_velocity_time_convention(self):
        actor = FlowMatchingPolicy(velocity_net(), action_dim=H * A)
        policy = FlowMatchingPolicyAdapter(actor, H, A)
        obs, x = torch.randn(3, OBS), torch.randn(3, H, A)
        t = torch.tensor([1.0, 0.4, 0.0])
        cond = policy.encode(TensorDict(observation=obs, batch_size=[3]))
        # RtS time t = 1 - TorchRL time; dx/dt flips sign
        expected = -actor.module.velocity(obs, x.reshape(3, -1), (1 - t).unsqueeze(-1))
        torch.testing.assert_close(policy.velocity(x, t, cond), expected.reshape(3, H, A))

    def test_encode_tokens_and_attributes(self):
        actor = FlowMatchingPolicy(velocity_net(), action_dim=H * A, num_steps=7)
        policy = FlowMatchingPolicyAdapter(actor, H, A)
        assert isinstance(policy, GenerativePolicy) and policy.kind == "flow"
        assert (policy.chunk_size, policy.action_dim, policy.num_steps) == (H, A, 7)
        obs = torch.randn(5, OBS)
        cond = policy.encode(TensorDict(observation=obs, batch_size=[5]))
        assert cond.batch_size == torch.Size([5])
        assert torch.equal(cond["tokens"], obs.reshape(5, 1, 1, 1, OBS))
        x = torch.randn(2, H, A)
        assert torch.equal(policy.normalize(x), x)

    def test_token_fn(self):
        actor = FlowMatchingPolicy(velocity_net(), action_dim=H * A)
        proj = torch.randn(OBS, 7, generator=torch.Generator().manual_seed(2))
        policy = FlowMatchingPolicyAdapter(actor, H, A, token_fn=lambda o: torch.tanh(o @ proj))
        obs = torch.randn(3, OBS)
        cond = policy.encode(TensorDict(observation=obs, batch_size=[3]))
        assert torch.equal(cond["tokens"], torch.tanh(obs @ proj).reshape(3, 1, 1, 1, 7))
        assert torch.equal(cond["observation"], obs)  # the velocity still reads the observation
        # the retrieval key lives in the token space: key_dim 7
        memory = SuccessMemory(7, H, A)
        rts = RetrieveThenSteerPolicy(policy, memory)
        td = rts(TensorDict(observation=obs, batch_size=[3]))
        feats = torch.tanh(obs @ proj)
        torch.testing.assert_close(td["rts", "key"], feats / feats.norm(dim=-1, keepdim=True))
        memory.extend(td["rts", "key"], td["vla_action", "chunk"])
        td = rts(TensorDict(observation=obs, batch_size=[3]))
        assert td["rts", "has_prior"].all()
        torch.testing.assert_close(td["rts", "sims"][:, 0], torch.ones(3))

    def test_nested_observation_key(self):
        torch.manual_seed(0)
        net = torch.nn.Sequential(torch.nn.Linear(6 + 3 * 4 + 1, 16), torch.nn.Tanh(),
                                  torch.nn.Linear(16, 3 * 4))
        actor = FlowMatchingPolicy(net, action_dim=12, in_keys=[("observation", "state")])
        policy = FlowMatchingPolicyAdapter(actor, 3, 4)
        rts = RetrieveThenSteerPolicy(policy, SuccessMemory(6, 3, 4))
        env = TransformedEnv(ToyVLAEnv(batch_size=[2], seed=0), InitTracker())
        rollout = env.rollout(4, MultiStepActorWrapper(rts, n_steps=3))
        assert rollout["action"].shape == (2, 4, 4)
        assert (rollout["action"].abs() <= 1.0).all()

    def test_chunk_size_mismatch(self):
        actor = FlowMatchingPolicy(velocity_net(), action_dim=H * A)
        with pytest.raises(ValueError, match="chunk_size"):
            FlowMatchingPolicyAdapter(actor, H + 1, A)

    def test_actor_frozen_in_place(self):
        actor = FlowMatchingPolicy(velocity_net(), action_dim=H * A)
        actor.train()
        FlowMatchingPolicyAdapter(actor, H, A)
        assert not actor.training
        assert all(not p.requires_grad for p in actor.parameters())


class TestDiffusionAdapter:
    def make(self, num_steps=20, seed=0):
        torch.manual_seed(seed)
        actor = DiffusionActor(action_dim=H * A, obs_dim=OBS, num_steps=num_steps)
        return actor, DiffusionActorAdapter(actor, H, A)

    def test_schedule_and_attributes(self):
        actor, policy = self.make(num_steps=15)
        assert policy.kind == "diffusion" and policy.num_steps == 15
        betas = torch.linspace(1e-4, 0.02, 15)
        torch.testing.assert_close(policy.alphas_cumprod, torch.cumprod(1 - betas, 0))
        assert policy.alphas_cumprod is actor.module.alphas_cumprod

    def test_denoise_reads_action_observation_step(self):
        actor, policy = self.make()
        obs, x = torch.randn(3, OBS), torch.randn(3, H, A)
        cond = policy.encode(TensorDict(observation=obs, batch_size=[3]))
        n = torch.tensor([7, 7, 7])
        inp = torch.cat([x.reshape(3, -1), obs, torch.full((3, 1), 7.0)], -1)
        torch.testing.assert_close(policy.denoise(x, n, cond),
                                   actor.module.score_network(inp).reshape(3, H, A))
        assert torch.equal(cond["tokens"], obs.reshape(3, 1, 1, 1, OBS))

    def test_deterministic_ddpm_through_rts_equals_actor(self):
        actor, policy = self.make()
        obs = torch.randn(4, OBS)
        with set_interaction_type(InteractionType.DETERMINISTIC):
            ref = actor(TensorDict(observation=obs, batch_size=[4]))["action"]
        rts = RetrieveThenSteerPolicy(policy, SuccessMemory(OBS, H, A),
                                      sampler=DDPMSampler(stochastic=False))
        td = rts(TensorDict({"observation": obs, ("rts", "noise"): torch.zeros(4, H, A)},
                            batch_size=[4]))
        torch.testing.assert_close(td["vla_action", "chunk"], ref.reshape(4, H, A),
                                   rtol=1e-5, atol=1e-5)

    def test_chunk_size_mismatch(self):
        actor = DiffusionActor(action_dim=H * A, obs_dim=OBS, num_steps=5)
        with pytest.raises(ValueError, match="action_dim"):
            DiffusionActorAdapter(actor, H, A + 1)

    def test_actor_frozen_in_place(self):
        actor, _ = self.make()
        assert not actor.training
        assert all(not p.requires_grad for p in actor.parameters())
