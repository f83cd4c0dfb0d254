"""Action-chunk samplers: base and prior-guided flow / diffusion, and the replay baselines.

Every sampler is called as ``sampler(policy, cond, noise, prior=..., t0=..., has_prior=...)``
and returns a chunk in the policy's normalised action space. Elements without a prior
(``has_prior = False``) follow exactly the base sampler's arithmetic for the same noise.
Samplers are built by name with :func:`make_sampler`, so a config swaps them.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from torch import Tensor

from rts_torchrl.functional import prior_init
from rts_torchrl.policies.base import GenerativePolicy

__all__ = [
    "Sampler",
    "FlowEulerSampler",
    "PriorGuidedFlowSampler",
    "EulerRun",
    "chain_noise",
    "DDPMSampler",
    "PriorGuidedDDPMSampler",
    "DDIMSampler",
    "PriorGuidedDDIMSampler",
    "DirectReplay",
    "OutputInterpolation",
    "BestOfNSampler",
    "SAMPLERS",
    "make_sampler",
]


def _masked_update(x: Tensor, active: Tensor, cond: TensorDictBase, fn) -> Tensor:
    """``fn(x, cond) -> x_new`` applied where ``active``; other rows keep ``x``.

    The step is evaluated on the whole batch, so every row sees the same arithmetic as in
    an all-active batch (a row without a prior matches the base sampler bit for bit).
    """
    if not bool(active.any()):
        return x
    new = fn(x, cond)
    if bool(active.all()):
        return new
    return torch.where(active.reshape(-1, *([1] * (x.ndim - 1))), new, x)


def _forward_noised(prior: Tensor, noise: Tensor, abar: Tensor, has_prior: Tensor) -> Tensor:
    r""":math:`\sqrt{\bar\alpha} a_{elite} + \sqrt{1 - \bar\alpha}\,\epsilon` per element (``abar [B]``);
    pure noise where there is no prior."""
    shape = (-1, *([1] * (noise.ndim - 1)))
    ab = abar.reshape(shape)
    noised = ab.sqrt() * prior + (1.0 - ab).sqrt() * noise
    return torch.where(has_prior.reshape(shape), noised, noise)


def chain_noise(noise: Tensor, steps: int) -> Tensor:
    r"""``[B, steps, *noise.shape[1:]]`` standard normal draws, row ``b`` from a generator
    seeded by a hash of ``noise[b]``'s bytes: the per-step noise of a stochastic chain as a
    function of its starting noise (the same row gives the same draws in any batch).

    Examples:
        >>> noise = torch.randn(3, 4, 2, generator=torch.Generator().manual_seed(0))
        >>> z = chain_noise(noise, 5)
        >>> z.shape, torch.equal(chain_noise(noise[1:2], 5)[0], z[1])
        (torch.Size([3, 5, 4, 2]), True)
    """
    import hashlib

    rows = []
    for row in noise.detach().cpu().contiguous():
        digest = hashlib.blake2b(row.reshape(-1).view(torch.uint8).numpy().tobytes(), digest_size=8)
        gen = torch.Generator().manual_seed(int.from_bytes(digest.digest(), "little") >> 1)
        rows.append(torch.randn((steps, *row.shape), generator=gen, dtype=noise.dtype))
    return torch.stack(rows).to(noise.device) if rows else noise.new_empty((0, steps, *noise.shape[1:]))


class Sampler:
    """Base class: ``kind`` is the policy kind it drives, ``uses_prior`` whether RtS runs retrieval."""

    kind: str = "flow"
    uses_prior: bool = False

    def _check(self, policy: GenerativePolicy) -> None:
        if policy.kind != self.kind:
            raise ValueError(
                f"{type(self).__name__} drives {self.kind} policies, but "
                f"{type(policy).__name__} is a {policy.kind} policy. Pick a {policy.kind} "
                f"sampler from {sorted(n for n, c in SAMPLERS.items() if c.kind == policy.kind)}."
            )

    def __call__(
        self,
        policy: GenerativePolicy,
        cond: TensorDictBase,
        noise: Tensor,
        *,
        prior: Tensor | None = None,
        t0: Tensor | None = None,
        has_prior: Tensor | None = None,
    ) -> Tensor:
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class EulerRun:
    r"""An Euler integration of a flow policy's velocity (:meth:`FlowEulerSampler.integrate`)
    under way: :meth:`step` takes its next iteration, :meth:`finish` the rest.

    Built by :meth:`FlowEulerSampler.start`. Each row runs ``ceil(t0 N)`` steps of the base
    size ``1/N`` (the last one shortened), right-aligned, so a batch takes
    ``max ceil(t0 N)`` iterations (:attr:`total`); rows that start at ``t0 = 1`` take their
    first step from ``first_velocity`` where it is given. Stepping it to the end is
    :meth:`~FlowEulerSampler.integrate`, bit for bit.
    :class:`~rts_torchrl.modules.RetrieveThenSteerPolicy` steps the base schedule (every
    row from :math:`x_1 = \epsilon`) while its memory search runs on the background thread,
    and hands the run to :class:`PriorGuidedFlowSampler`, which finishes it where no row
    starts from a prior.

    Attributes:
        x (Tensor): the state after :attr:`iterations` iterations.
        iterations (int): iterations taken so far (a row that took its first step from
            ``first_velocity`` at construction sits out its first iteration).
        total (int): iterations to take in all.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.modules import FlowMatchingPolicy
        >>> from rts_torchrl.policies import FlowMatchingPolicyAdapter
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <torch._C.Generator object at ...>
        >>> actor = FlowMatchingPolicy(torch.nn.Linear(3 + 4 + 1, 4), action_dim=4)
        >>> policy = FlowMatchingPolicyAdapter(actor, chunk_size=2, action_dim=2)
        >>> cond = policy.encode(TensorDict(observation=torch.randn(1, 3), batch_size=[1]))
        >>> noise, ones = torch.randn(1, 2, 2), torch.ones(1)
        >>> run = FlowEulerSampler.start(policy, cond, noise, ones)
        >>> run.step(); run.iterations, run.total
        (1, 10)
        >>> torch.equal(run.finish(), FlowEulerSampler.integrate(policy, cond, noise, ones))
        True
    """

    def __init__(self, policy: GenerativePolicy, cond: TensorDictBase, x: Tensor, t0: Tensor, *,
                 first_velocity: Tensor | None = None) -> None:
        n = policy.num_steps
        t0 = t0.to(x.dtype)
        self._start = start = t0 * n
        steps = torch.ceil(start - 1e-6).clamp(1, n).to(torch.long)
        self._done_first = torch.zeros_like(steps, dtype=torch.bool)
        if first_velocity is not None:
            if first_velocity.shape != x.shape:
                raise ValueError(
                    f"FlowEulerSampler: first_velocity {tuple(first_velocity.shape)} must have "
                    f"the shape of the state {tuple(x.shape)}."
                )
            self._done_first = t0 >= 1.0  # only these rows' first step is at t = 1
            dt = (start / n).clamp(max=1.0 / n).reshape(-1, *([1] * (x.ndim - 1)))
            x = torch.where(self._done_first.reshape(dt.shape), x - dt * first_velocity, x)
        self._policy, self._cond, self._n = policy, cond, n
        self.x = x
        self.total = int(steps.max())
        self._offset = self.total - steps  # right-aligned schedules
        self.iterations = 0

    @property
    def done(self) -> bool:
        """Whether every iteration has been taken."""
        return self.iterations >= self.total

    def step(self) -> None:
        """Take the next iteration (nothing once :attr:`done`)."""
        j = self.iterations
        if j >= self.total:
            return
        policy, n = self._policy, self._n
        k = (j - self._offset).clamp(min=0)  # each row's own step index
        t = (self._start - k) / n
        dt = t.clamp(max=1.0 / n)
        active = (j >= self._offset) & ~(self._done_first & (k == 0))

        def step(x_sub, cond_sub, t=t, dt=dt):
            v = policy.velocity(x_sub, t, cond_sub)
            return x_sub - dt.reshape(-1, *([1] * (x_sub.ndim - 1))) * v

        self.x = _masked_update(self.x, active, self._cond, step)
        self.iterations = j + 1

    def finish(self) -> Tensor:
        """Take the remaining iterations; the final state."""
        while self.iterations < self.total:
            self.step()
        return self.x


class FlowEulerSampler(Sampler):
    r"""The base flow sampler: Euler from :math:`x_1 = \epsilon` to :math:`t = 0` in ``N`` steps.

    :math:`x_{t - \Delta t} = x_t - \Delta t\, v_\theta(x_t, t, z)`, :math:`\Delta t = 1/N`.
    """

    kind = "flow"

    @staticmethod
    def integrate(policy: GenerativePolicy, cond: TensorDictBase, x: Tensor, t0: Tensor, *,
                  first_velocity: Tensor | None = None) -> Tensor:
        """Euler from per-element ``t0`` to 0 with the base step ``1/N`` (last step shortened).

        ``ceil(t0 N)`` steps; for ``t0 = 1`` this is exactly the base sampler. The rows'
        schedules are right-aligned: a row with fewer steps starts later, so every row takes
        its last step in the last iteration and a batch costs ``max ceil(t0 N)`` evaluations.
        :meth:`start` runs the same integration an iteration at a time.

        Keyword Args:
            first_velocity (Tensor, optional): ``[B, H, A]`` :math:`v_\theta(x, 1, z)`, already
                evaluated on this batch (by :class:`~rts_torchrl.modules.RetrieveThenSteerPolicy`
                for its agreement stages): the elements that start at ``t0 = 1`` take their
                first step from it instead of evaluating the velocity again, with the same
                arithmetic, so a batch costs no more evaluations than the base sampler.
        """
        return EulerRun(policy, cond, x, t0, first_velocity=first_velocity).finish()

    @staticmethod
    def start(policy: GenerativePolicy, cond: TensorDictBase, x: Tensor, t0: Tensor, *,
              first_velocity: Tensor | None = None) -> EulerRun:
        """:meth:`integrate` prepared, not run: an :class:`EulerRun` whose
        :meth:`~EulerRun.step` takes its iterations one at a time (the same arithmetic)."""
        return EulerRun(policy, cond, x, t0, first_velocity=first_velocity)

    def __call__(self, policy, cond, noise, *, prior=None, t0=None, has_prior=None,
                 first_velocity=None, base_run=None):
        """The base chunk; ``base_run``: an :class:`EulerRun` of this schedule from ``noise``
        (``start(policy, cond, noise, ones, first_velocity=first_velocity)``), part of the
        way, which is finished instead of starting over."""
        self._check(policy)
        if base_run is not None:
            return base_run.finish()
        ones = noise.new_ones(noise.shape[0])
        return self.integrate(policy, cond, noise, ones, first_velocity=first_velocity)


class PriorGuidedFlowSampler(FlowEulerSampler):
    r"""Starts the flow at :math:`x_{t_0} = (1 - t_0)\, a_{elite} + t_0 \epsilon` (Sec. 3.3).

    Integrates the same velocity field from the per-element :math:`t_0` to 0 with the base
    step size, i.e. ``ceil(t0 N)`` velocity evaluations instead of ``N``. ``first_velocity``
    (see :meth:`FlowEulerSampler.integrate`) is reused by the elements without a prior.
    ``base_run`` (see :class:`EulerRun`): the base schedule from ``noise``, part of the way
    (the policy's steps while its memory search ran), finished where every element's start is
    the base sampler's (no prior, or a prior at ``t0 = 1`` whose start state is the noise) and
    otherwise dropped.
    """

    uses_prior = True

    def __call__(self, policy, cond, noise, *, prior=None, t0=None, has_prior=None,
                 first_velocity=None, base_run=None):
        self._check(policy)
        if prior is None or t0 is None or has_prior is None or not bool(has_prior.any()):
            # no element steers: the base sampler (the same arithmetic, without the prior)
            return super().__call__(policy, cond, noise, first_velocity=first_velocity,
                                    base_run=base_run)
        t0 = torch.where(has_prior, t0.to(noise.dtype), torch.ones_like(t0, dtype=noise.dtype))
        x = torch.where(has_prior.reshape(-1, 1, 1), prior_init(prior, noise, t0), noise)
        if (base_run is not None and bool((t0 >= 1.0).all()) and torch.equal(x, noise)
                and torch.equal(torch.signbit(x), torch.signbit(noise))):
            # every element starts where the base sampler does, to the bit (the start of a
            # prior at t0 = 1 turns a -0.0 of the noise into +0.0: that start is not the run's)
            return base_run.finish()
        return self.integrate(policy, cond, x, t0, first_velocity=first_velocity)


class DDPMSampler(Sampler):
    r"""Ancestral DDPM reverse chain over all ``T`` timesteps (epsilon prediction).

    :math:`x_{n-1} = \frac{1}{\sqrt{\alpha_n}}\big(x_n - \frac{\beta_n}{\sqrt{1 - \bar\alpha_n}}
    \epsilon_\theta\big) + \sigma_n z`, :math:`\sigma_n^2 = \beta_n`, no noise at ``n = 0``.

    Keyword Args:
        stochastic (bool, optional): add :math:`\sigma_n z`. ``False`` gives the
            deterministic chain TorchRL's :class:`~torchrl.modules.DiffusionActor` runs under
            ``InteractionType.DETERMINISTIC``. Defaults to ``True``.
        generator (torch.Generator, optional): one stream the per-step noise is drawn from,
            step after step. Without it (the default) each row's :math:`z_1 .. z_{T-1}` are
            a function of that row's starting noise (:func:`chain_noise`): a chain is
            reproducible from its noise tensor, whatever the batch, and two arms that share
            the decision noise (``paired_noise``) share every :math:`z_n` too — a
            prior-guided chain started at :math:`n_0` adds the base chain's :math:`z_n` at
            each of its steps.
    """

    kind = "diffusion"

    def __init__(self, *, stochastic: bool = True, generator: torch.Generator | None = None) -> None:
        self.stochastic = stochastic
        self.generator = generator

    def _chain_noise(self, noise: Tensor, num_train: int) -> Tensor | None:
        if not self.stochastic or self.generator is not None:
            return None
        return chain_noise(noise, num_train)

    @staticmethod
    def start_index(t0: Tensor, num_train: int) -> Tensor:
        """Scheduler timestep closest to ``t0 * T``: ``n0 = round(t0 T) - 1`` clipped to ``[0, T-1]``."""
        return (torch.round(t0 * num_train) - 1).clamp(0, num_train - 1).to(torch.long)

    def run(self, policy, cond, x: Tensor, n0: Tensor, z: Tensor | None = None) -> Tensor:
        """The chain from timestep ``n0`` per row; ``z`` (``[B, T, H, A]``, optional) the
        per-step noise, ``z[:, n]`` added at step ``n`` (else drawn from ``generator``)."""
        abar = policy.alphas_cumprod.to(device=x.device, dtype=torch.float64)
        prev = torch.cat([abar.new_ones(1), abar[:-1]])
        alphas = abar / prev
        betas = 1.0 - alphas
        for n in range(int(n0.max()), -1, -1):
            active = n0 >= n
            a_n, b_n, ab_n = (float(v[n]) for v in (alphas, betas, abar))

            def step(x_sub, cond_sub, n=n, a_n=a_n, b_n=b_n, ab_n=ab_n):
                steps = torch.full((x_sub.shape[0],), n, dtype=torch.long, device=x_sub.device)
                eps = policy.denoise(x_sub, steps, cond_sub)
                out = (x_sub - (b_n / math.sqrt(1.0 - ab_n)) * eps) / math.sqrt(a_n)
                if self.stochastic and n > 0:
                    z_n = z[:, n] if z is not None else torch.randn(
                        x_sub.shape, generator=self.generator, dtype=x_sub.dtype, device=x_sub.device)
                    out = out + math.sqrt(b_n) * z_n
                return out

            x = _masked_update(x, active, cond, step)
        return x

    def __call__(self, policy, cond, noise, *, prior=None, t0=None, has_prior=None):
        self._check(policy)
        n_train = policy.alphas_cumprod.shape[0]
        n0 = torch.full((noise.shape[0],), n_train - 1, dtype=torch.long, device=noise.device)
        return self.run(policy, cond, noise, n0, self._chain_noise(noise, n_train))


class PriorGuidedDDPMSampler(DDPMSampler):
    r"""Forward-noises the prior to :math:`n_0` and denoises from there (App. B).

    :math:`x_{n_0} = \sqrt{\bar\alpha_{n_0}}\, a_{elite} + \sqrt{1 - \bar\alpha_{n_0}}\,\epsilon`,
    :math:`n_0` the timestep closest to :math:`t_0 T`. A row with :math:`t_0 = 1` (no
    guidance) runs the base chain from the noise, as the flow sampler does.
    """

    uses_prior = True

    def __call__(self, policy, cond, noise, *, prior=None, t0=None, has_prior=None):
        self._check(policy)
        if prior is None or t0 is None or has_prior is None:
            return super().__call__(policy, cond, noise)
        has_prior = has_prior & (t0 < 1)  # t0 = 1 (n0 = T): no guidance, the base chain
        abar = policy.alphas_cumprod.to(noise)
        n_train = abar.shape[0]
        n0 = torch.where(has_prior, self.start_index(t0, n_train),
                         torch.full_like(has_prior, n_train - 1, dtype=torch.long))
        x = _forward_noised(prior, noise, abar[n0], has_prior)
        return self.run(policy, cond, x, n0, self._chain_noise(noise, n_train))


class DDIMSampler(Sampler):
    r"""Deterministic DDIM (:math:`\eta = 0`) over ``S`` evenly spaced timesteps.

    Grid :math:`\tau_i = i \lfloor T / S \rfloor`; each step predicts
    :math:`\hat x_0 = (x - \sqrt{1 - \bar\alpha_\tau}\,\epsilon) / \sqrt{\bar\alpha_\tau}` and
    moves to :math:`\sqrt{\bar\alpha_{\tau'}}\hat x_0 + \sqrt{1 - \bar\alpha_{\tau'}}\,\epsilon`
    (:math:`\bar\alpha = 1` after the last step).

    Keyword Args:
        num_inference_steps (int, optional): ``S``. Defaults to the policy's ``num_steps``
            capped at 10.
    """

    kind = "diffusion"

    def __init__(self, *, num_inference_steps: int | None = None) -> None:
        if num_inference_steps is not None and num_inference_steps < 1:
            raise ValueError(f"DDIMSampler: num_inference_steps must be >= 1, got {num_inference_steps}.")
        self.num_inference_steps = num_inference_steps

    def grid(self, num_train: int, num_steps: int) -> Tensor:
        s = self.num_inference_steps or min(10, num_steps)
        s = min(s, num_train)
        return torch.arange(s) * (num_train // s)

    def run(self, policy, cond, x: Tensor, start: Tensor, grid: Tensor,
            first_eps: Tensor | None = None, noise_rows: Tensor | None = None) -> Tensor:
        r"""DDIM from grid index ``start`` per row. ``first_eps`` (``[B, H, A]``, optional)
        is :math:`\epsilon_	heta` of the pure noise at the top grid step, already computed
        (:meth:`first_estimate`); the rows ``noise_rows`` (``[B]`` bool, default all) still
        hold that noise and take their top step from it instead of evaluating it again."""
        abar = policy.alphas_cumprod.to(device=x.device, dtype=torch.float64)
        top = grid.numel() - 1
        if first_eps is not None and noise_rows is None:
            noise_rows = torch.ones(x.shape[0], dtype=torch.bool, device=x.device)
        for i in range(int(start.max()), -1, -1):
            active = start >= i
            ab = float(abar[grid[i]])
            ab_prev = float(abar[grid[i - 1]]) if i > 0 else 1.0
            n = int(grid[i])

            def step(x_sub, cond_sub, n=n, ab=ab, ab_prev=ab_prev, active=active, i=i):
                reuse = first_eps is not None and i == top
                if reuse and not bool((active & ~noise_rows).any()):
                    eps = first_eps
                else:
                    steps = torch.full((x_sub.shape[0],), n, dtype=torch.long, device=x_sub.device)
                    eps = policy.denoise(x_sub, steps, cond_sub)
                    if reuse:  # a steered row starts at the top too (t0 near 1)
                        eps = torch.where(noise_rows.reshape(-1, 1, 1), first_eps, eps)
                x0 = (x_sub - math.sqrt(1.0 - ab) * eps) / math.sqrt(ab)
                return math.sqrt(ab_prev) * x0 + math.sqrt(1.0 - ab_prev) * eps

            x = _masked_update(x, active, cond, step)
        return x

    def first_estimate(self, policy, cond, noise: Tensor) -> tuple[Tensor, Tensor]:
        r"""The base chain's first evaluation and what it says of the data:
        ``(eps, x0)`` with :math:`\epsilon = \epsilon_	heta(\epsilon_{noise}, 	au_{S-1}, z)`
        and :math:`\hat x_0 = (\epsilon_{noise} - \sqrt{1 - arlpha}\,\epsilon) / \sqrt{arlpha}`
        at the top grid step: the policy's denoised estimate from pure noise (its mean action
        when :math:`arlpha_{	au_{S-1}}` is small, as with a cosine schedule), for
        :class:`~rts_torchrl.modules.PolicyAgreementGate`. Pass ``eps`` back as
        ``first_eps`` and the chain does not evaluate that step again.

        Examples:
            >>> import torch
            >>> from rts_torchrl.policies import ReferenceVLA, ReferenceVLAConfig
            >>> cfg = ReferenceVLAConfig(image_size=(32, 32), state_dim=2, action_dim=2,
            ...                          chunk_size=4, d_model=16, num_heads=2, kind="diffusion")
            >>> policy = ReferenceVLA(cfg)
            >>> from tensordict import TensorDict
            >>> td = TensorDict({("observation", "image", "top"): torch.zeros(1, 3, 32, 32),
            ...                  ("observation", "state"): torch.zeros(1, 2)}, [1])
            >>> cond, noise, ddim = policy.encode(td), torch.randn(1, 4, 2), DDIMSampler()
            >>> eps, x0 = ddim.first_estimate(policy, cond, noise)
            >>> torch.equal(ddim(policy, cond, noise, first_eps=eps), ddim(policy, cond, noise))
            True
        """
        self._check(policy)
        grid = self.grid(policy.alphas_cumprod.shape[0], policy.num_steps)
        n = int(grid[-1])
        ab = float(policy.alphas_cumprod.to(dtype=torch.float64)[n])
        steps = torch.full((noise.shape[0],), n, dtype=torch.long, device=noise.device)
        eps = policy.denoise(noise, steps, cond)
        return eps, (noise - math.sqrt(1.0 - ab) * eps) / math.sqrt(ab)

    def start_index(self, t0: Tensor, num_train: int, num_steps: int) -> Tensor:
        """``[B]`` index of the grid step closest to the timestep ``round(t0 T) - 1``
        (:meth:`DDPMSampler.start_index`), where :class:`PriorGuidedDDIMSampler` starts."""
        grid = self.grid(num_train, num_steps)
        target = DDPMSampler.start_index(t0, num_train)
        return (grid.unsqueeze(0) - target.reshape(-1, 1)).abs().argmin(-1).reshape(t0.shape)

    def start_steps(self, t0: Tensor, num_train: int, num_steps: int) -> Tensor:
        """``[B]`` network evaluations of :class:`PriorGuidedDDIMSampler` started at ``t0``
        (:meth:`start_index` plus one).

        Examples:
            >>> DDIMSampler().start_steps(torch.tensor([1.0, 0.9, 0.85, 0.5]), 100, 10)
            tensor([10, 10,  9,  6])
        """
        return self.start_index(t0, num_train, num_steps) + 1

    def __call__(self, policy, cond, noise, *, prior=None, t0=None, has_prior=None,
                 first_eps=None):
        self._check(policy)
        grid = self.grid(policy.alphas_cumprod.shape[0], policy.num_steps)
        start = torch.full((noise.shape[0],), grid.numel() - 1, dtype=torch.long)
        return self.run(policy, cond, noise, start, grid, first_eps=first_eps)


class PriorGuidedDDIMSampler(DDIMSampler):
    """DDIM started from the forward-noised prior at the grid step closest to ``t0 * T``; a row
    with ``t0 = 1`` (no guidance) runs the base chain from the noise, as the flow sampler does."""

    uses_prior = True

    def __call__(self, policy, cond, noise, *, prior=None, t0=None, has_prior=None,
                 first_eps=None):
        self._check(policy)
        if prior is None or t0 is None or has_prior is None:
            return super().__call__(policy, cond, noise, first_eps=first_eps)
        has_prior = has_prior & (t0 < 1)  # t0 = 1 (n0 = T): no guidance, the base chain
        abar = policy.alphas_cumprod.to(noise)
        n_train = abar.shape[0]
        grid = self.grid(n_train, policy.num_steps)
        start = self.start_index(t0, n_train, policy.num_steps)
        start = torch.where(has_prior, start, torch.full_like(start, grid.numel() - 1))
        x = _forward_noised(prior, noise, abar[grid[start]], has_prior)
        return self.run(policy, cond, x, start, grid, first_eps=first_eps, noise_rows=~has_prior)


class DirectReplay(Sampler):
    """Baseline: execute the elite prior itself; the base sampler where there is none."""

    uses_prior = True

    def __init__(self, base: Sampler) -> None:
        self.base = base
        self.kind = base.kind

    def __call__(self, policy, cond, noise, *, prior=None, t0=None, has_prior=None):
        sample = self.base(policy, cond, noise)
        if prior is None or has_prior is None:
            return sample
        return torch.where(has_prior.reshape(-1, 1, 1), prior, sample)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(base={self.base!r})"


class OutputInterpolation(Sampler):
    r"""Baseline: :math:`\lambda\, a_{elite} + (1 - \lambda)\, \hat a_{base}` where a prior exists."""

    uses_prior = True

    def __init__(self, base: Sampler, *, lam: float = 0.5) -> None:
        if not 0.0 <= lam <= 1.0:
            raise ValueError(f"OutputInterpolation: lam must be in [0, 1], got {lam!r}.")
        self.base = base
        self.kind = base.kind
        self.lam = float(lam)

    def __call__(self, policy, cond, noise, *, prior=None, t0=None, has_prior=None):
        sample = self.base(policy, cond, noise)
        if prior is None or has_prior is None:
            return sample
        mixed = self.lam * prior + (1.0 - self.lam) * sample
        return torch.where(has_prior.reshape(-1, 1, 1), mixed, sample)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(base={self.base!r}, lam={self.lam})"


class BestOfNSampler(Sampler):
    r"""Best-of-N (the TACO / RoboMonkey family): ``N`` chunks from the frozen policy's own
    sampler, the one a verifier over the success memory scores highest.

    Sample ``0`` is drawn from the decision's noise; samples ``1..N-1`` from noises derived
    from it deterministically (a generator seeded with a hash of its bytes), so the choice is
    reproducible and a decision without a verdict (no candidates behind it: empty memory, a
    closed gate) is exactly the base sampler's chunk for that noise, also beside rows with a
    verdict in the same batch. The ``N`` chunks run as one batch of the base sampler (in a
    batch where only some rows have a verdict: the base call on the batch, then the ``N - 1``
    extra chunks of the rows with one).

    Verifiers, in the policy's normalised action space, over the retrieved candidates
    :math:`c_k` that passed the pipeline's filters with the aggregation's weights :math:`w_k`:

    * ``"density"``: a kernel density (pseudo-count) of the successful chunks,
      :math:`\log \sum_k w_k \exp(-\lVert x - c_k \rVert^2 / (2 \sigma^2 H A))`,
      :math:`\sigma` = ``bandwidth``;
    * ``"prior"``: closeness to the elite prior, :math:`-\lVert x - a_{elite} \rVert^2`.

    The progress critic is no verifier here: it scores observations, and a chunk's outcome is
    observed only once it has been executed (there is no dynamics model to roll it out).

    Args:
        base (Sampler): the frozen policy's sampler (``flow_euler`` / ``ddim``).

    Keyword Args:
        num_samples (int, optional): ``N``. Defaults to ``4``.
        verifier (str, optional): ``"density"`` or ``"prior"``. Defaults to ``"density"``.
        bandwidth (float, optional): :math:`\sigma` of the density. Defaults to ``0.25``.

    Examples:
        >>> import torch
        >>> x = torch.tensor([[[0.0]], [[1.0]], [[3.0]]])  # 3 samples of one decision
        >>> cands, w = torch.tensor([[[[0.9]], [[1.2]]]]), torch.tensor([[0.5, 0.5]])
        >>> BestOfNSampler.scores(x.unsqueeze(1), cands, w, bandwidth=0.25).argmax(0)
        tensor([1])
    """

    uses_prior = True
    wants_candidates = True  # RetrieveThenSteerPolicy passes the candidates and weights
    VERIFIERS = ("density", "prior")

    def __init__(self, base: Sampler, *, num_samples: int = 4, verifier: str = "density",
                 bandwidth: float = 0.25) -> None:
        if isinstance(num_samples, bool) or not isinstance(num_samples, int) or num_samples < 1:
            raise ValueError(f"BestOfNSampler: num_samples must be an integer >= 1, got "
                             f"{num_samples!r}.")
        if verifier not in self.VERIFIERS:
            raise ValueError(f"BestOfNSampler: verifier must be one of {list(self.VERIFIERS)}, "
                             f"got {verifier!r}.")
        if not float(bandwidth) > 0:
            raise ValueError(f"BestOfNSampler: bandwidth must be > 0, got {bandwidth!r}.")
        if base.uses_prior:
            raise ValueError(f"BestOfNSampler: base must be a base sampler, got {base!r}.")
        self.base, self.kind = base, base.kind
        self.num_samples, self.verifier, self.bandwidth = int(num_samples), verifier, float(bandwidth)

    def noises(self, noise: Tensor) -> Tensor:
        """``[N, B, H, A]``: the decision's noise and ``N - 1`` derived from it."""
        import hashlib

        if self.num_samples == 1:
            return noise.unsqueeze(0)
        digest = hashlib.blake2b(noise.detach().cpu().contiguous().numpy().tobytes(),
                                 digest_size=8).digest()
        gen = torch.Generator().manual_seed(int.from_bytes(digest, "little") % (2**63))
        extra = torch.randn((self.num_samples - 1, *noise.shape), generator=gen,
                            dtype=noise.dtype).to(noise.device)
        return torch.cat([noise.unsqueeze(0), extra])

    @staticmethod
    def scores(samples: Tensor, candidates: Tensor, weights: Tensor, *,
               bandwidth: float) -> Tensor:
        """``[N, B]`` density verifier of ``samples [N, B, H, A]`` over ``candidates
        [B, K, H, A]`` weighted by ``weights [B, K]`` (zero weight: not a candidate)."""
        d2 = ((samples.unsqueeze(2) - candidates.unsqueeze(0)) ** 2).flatten(3).mean(-1)
        logw = torch.where(weights > 0, weights.clamp_min(1e-30).log(),
                           torch.full_like(weights, float("-inf")))
        return torch.logsumexp(logw.unsqueeze(0) - d2 / (2 * bandwidth ** 2), dim=-1)

    def __call__(self, policy, cond, noise, *, prior=None, t0=None, has_prior=None,
                 first_velocity=None, candidates=None, weights=None):
        self._check(policy)
        b = noise.shape[0]
        verdict = has_prior is not None and bool(has_prior.any()) and self.num_samples > 1
        if verdict and self.verifier == "density" and (candidates is None or weights is None):
            raise ValueError("BestOfNSampler: the density verifier needs the candidates and "
                             "their weights (RetrieveThenSteerPolicy passes them).")
        if not verdict:  # the base sampler's chunk
            return self._base_chunk(policy, cond, noise, first_velocity)
        n = self.num_samples
        noises = self.noises(noise)  # [N, B, H, A]
        if bool(has_prior.all()):  # the N chunks as one batch of the base sampler
            many = cond.unsqueeze(0).expand(n, *cond.batch_size).reshape(n * b)
            samples = self.base(policy, many, noises.reshape(n * b, *noise.shape[1:]))
            samples = samples.reshape(n, b, *noise.shape[1:])
        else:
            # rows without a verdict keep the base sampler's own call on this batch (a row's
            # bits can depend on the batch it runs in); the others' N - 1 extra chunks after
            rows = has_prior.nonzero(as_tuple=True)[0]
            first = self._base_chunk(policy, cond, noise, first_velocity)
            many = cond[rows].unsqueeze(0).expand(n - 1, rows.numel()).reshape(-1)
            extra = self.base(policy, many, noises[1:, rows].reshape(-1, *noise.shape[1:]))
            samples = first.unsqueeze(0).repeat(n, *([1] * first.ndim))
            samples[1:, rows] = extra.reshape(n - 1, rows.numel(), *noise.shape[1:])
        if self.verifier == "density":
            score = self.scores(samples, candidates.to(samples), weights.to(samples),
                                bandwidth=self.bandwidth)
        else:
            score = -((samples - prior.to(samples).unsqueeze(0)) ** 2).flatten(2).sum(-1)
        best = score.argmax(0)  # [B]
        best = torch.where(has_prior, best, torch.zeros_like(best))  # no verdict: sample 0
        return samples[best, torch.arange(b)]

    def _base_chunk(self, policy, cond, noise, first_velocity):
        """The base sampler's own call on the batch (its first velocity reused, as RtS does)."""
        if first_velocity is not None and isinstance(self.base, FlowEulerSampler):
            return self.base(policy, cond, noise, first_velocity=first_velocity)
        return self.base(policy, cond, noise)

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(base={self.base!r}, num_samples={self.num_samples}, "
                f"verifier={self.verifier!r})")


SAMPLERS: dict[str, type[Sampler]] = {
    "flow_euler": FlowEulerSampler,
    "prior_guided_flow": PriorGuidedFlowSampler,
    "ddpm": DDPMSampler,
    "prior_guided_ddpm": PriorGuidedDDPMSampler,
    "ddim": DDIMSampler,
    "prior_guided_ddim": PriorGuidedDDIMSampler,
    "direct_replay": DirectReplay,
    "output_interpolation": OutputInterpolation,
    "best_of_n": BestOfNSampler,
}

_BASE_OF = {"flow": "flow_euler", "diffusion": "ddim"}


def make_sampler(name: str, *, kind: str = "flow", base: str | None = None, **kwargs) -> Sampler:
    """Builds a sampler from its registry name.

    Args:
        name (str): one of :data:`SAMPLERS`.

    Keyword Args:
        kind (str, optional): policy kind for the replay baselines' base sampler
            (``"flow"`` or ``"diffusion"``). Defaults to ``"flow"``.
        base (str, optional): base sampler name of a replay baseline. Defaults to the
            kind's base (``flow_euler`` / ``ddim``).
        **kwargs: passed to the sampler.

    Raises:
        ValueError: for an unknown name, listing the valid ones.

    Examples:
        >>> make_sampler("prior_guided_flow")
        PriorGuidedFlowSampler()
        >>> make_sampler("output_interpolation", lam=0.3)
        OutputInterpolation(base=FlowEulerSampler(), lam=0.3)
    """
    if name not in SAMPLERS:
        raise ValueError(f"Unknown sampler {name!r}; valid samplers are {sorted(SAMPLERS)}.")
    cls = SAMPLERS[name]
    if cls in (DirectReplay, OutputInterpolation, BestOfNSampler):
        if kind not in _BASE_OF:
            raise ValueError(f"make_sampler: kind must be 'flow' or 'diffusion', got {kind!r}.")
        return cls(make_sampler(base or _BASE_OF[kind]), **kwargs)
    return cls(**kwargs)
