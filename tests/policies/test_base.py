"""GenerativePolicy defaults, freeze and parameter_hash."""

import hashlib

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from rts_torchrl.policies import GenerativePolicy, freeze, parameter_hash


class Params(nn.Module):
    """A module holding one parameter ``w`` and, optionally, one buffer ``b``."""

    def __init__(self, w, b=None):
        super().__init__()
        self.w = nn.Parameter(w)
        if b is not None:
            self.register_buffer("b", b)


def test_hash_is_deterministic():
    torch.manual_seed(0)
    a = nn.Sequential(nn.Linear(3, 4), nn.ReLU(), nn.Linear(4, 2))
    torch.manual_seed(0)
    b = nn.Sequential(nn.Linear(3, 4), nn.ReLU(), nn.Linear(4, 2))
    assert parameter_hash(a) == parameter_hash(a) == parameter_hash(b)


def test_hash_changes_with_any_value():
    lin = nn.Linear(3, 3)
    h = parameter_hash(lin)
    with torch.no_grad():
        lin.bias[2] += 1e-6
    assert parameter_hash(lin) != h
    buf = Params(torch.zeros(2), torch.zeros(3))
    h = parameter_hash(buf)
    buf.b[1] = 1.0
    assert parameter_hash(buf) != h


def test_hash_changes_with_dtype_and_name():
    w = torch.zeros(4)
    assert parameter_hash(Params(w)) != parameter_hash(Params(w.double()))
    renamed = nn.Module()
    renamed.v = nn.Parameter(w.clone())
    assert parameter_hash(Params(w)) != parameter_hash(renamed)


def test_hash_changes_with_shape():
    # the docstring promises the shapes are hashed: same bytes, different shape
    w = torch.arange(6.0)
    assert parameter_hash(Params(w.reshape(2, 3))) != parameter_hash(Params(w.reshape(3, 2)))


def test_hash_handles_scalars_bf16_and_empty():
    # 0-d buffers (as TorchRL's FlowMatchingModel low/high), bfloat16 and empty tensors
    m = Params(torch.ones(2, dtype=torch.bfloat16), torch.tensor(-1.0))
    h = parameter_hash(m)
    m.b.fill_(1.0)
    assert parameter_hash(m) != h
    empty = Params(torch.zeros(0, 3))
    assert len(parameter_hash(empty)) == 64
    assert parameter_hash(nn.ReLU()) == hashlib.sha256().hexdigest()


def test_hash_ignores_requires_grad_and_mode():
    lin = nn.Linear(2, 2)
    h = parameter_hash(lin)
    freeze(lin)
    assert parameter_hash(lin) == h


def test_freeze():
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(2, 2), nn.Dropout(0.5))
    net.train()
    out = freeze(net)
    assert out is net
    assert not net.training and not net[1].training
    assert all(not p.requires_grad for p in net.parameters())
    x = torch.ones(4, 2)
    assert torch.equal(net(x), net(x))  # dropout is off


class Bare(GenerativePolicy):
    chunk_size, action_dim, num_steps = 2, 1, 3


def test_generative_policy_defaults():
    policy = Bare()
    assert policy.kind == "flow"
    x = torch.randn(2, 2, 1)
    assert policy.normalize(x) is x and policy.unnormalize(x) is x
    with pytest.raises(NotImplementedError):
        policy.encode(TensorDict({}, batch_size=[2]))
    with pytest.raises(NotImplementedError, match="not a diffusion policy"):
        policy.denoise(x, torch.zeros(2, dtype=torch.long), TensorDict({}, batch_size=[2]))
    with pytest.raises(NotImplementedError, match="not a diffusion policy"):
        _ = policy.alphas_cumprod

    class BareDiffusion(GenerativePolicy):
        kind = "diffusion"

    with pytest.raises(NotImplementedError, match="not a flow-matching policy"):
        BareDiffusion().velocity(x, torch.ones(2), TensorDict({}, batch_size=[2]))
