"""Guidance whose confidence grows with evidence, and a per-episode steering switch."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from rts_torchrl.functional._checks import check_number
from rts_torchrl.functional.evidence import (
    _evidence_strength_of_number,
    agreement_strength,
    candidate_spread,
    distinct_count,
    evidence_strength,
    evidence_t0,
    prior_disagreement,
)
from rts_torchrl.keys import (
    AGREEMENT_KEY,
    CAND_ACTIONS_KEY,
    CAND_INDEX_KEY,
    CAND_MASK_KEY,
    EVIDENCE_KEY,
    HAS_PRIOR_KEY,
    MEAN_ACTION_KEY,
    PRIOR_KEY,
    SOURCE_EPISODES_KEY,
    STEER_KEY,
    T0_KEY,
)
from rts_torchrl.memory import SuccessMemory
from rts_torchrl.modules._keys import KeyedModule
from rts_torchrl.modules.guidance import AdaptiveGuidance

__all__ = ["EvidenceGuidance", "PolicyAgreementGate", "PolicyAgreementFilter"]


class EvidenceGuidance(AdaptiveGuidance):
    r"""Confidence that grows only with evidence (replaces :class:`AdaptiveGuidance`).

    The paper's rule sets :math:`t_0` from the mean similarity relative to a reference
    (``s_ref``), which a gate calibrated on the memory's own similarities makes relative: a
    memory of a few far-away episodes then steers at full strength, and retrieved neighbours
    from other situations make the robot worse (docs/retrieval.md: success 0.11 when the
    retrieved entries were more than 2 cm away, 1.00 within 2 cm). Here the strength is the
    product of two pieces of evidence, both measured on the kept candidates (past the gate and
    the DTW filter):

    * how many distinct successful episodes they come from, :math:`n`:
      :math:`\lambda_n = \mathrm{clip}((n - n_{min} + 1) / (n_{full} - n_{min} + 1), 0, 1)`;
    * how well they agree on what to do: the RMS spread :math:`d` of their action windows
      (normalised action space, :func:`~rts_torchrl.functional.candidate_spread`),
      :math:`\lambda_d = \mathrm{clip}((d_{high} - d) / (d_{high} - d_{low}), 0, 1)` —
      neighbours from the same situation agree, neighbours from different situations do not;

    and :math:`t_0 = 1 - \lambda_n \lambda_d (1 - t_0^{paper})` with :math:`t_0^{paper}` the
    paper's schedule (``fixed_t0`` replaces it). A decision with zero strength gets no prior
    (the base sampler), as does one whose input says ``("rts", "steer") == False`` (written by
    :class:`~rts_torchrl.envs.SteeringGuard`).

    Args:
        memory (SuccessMemory): the memory the candidates' rows index (for their episode ids).

    Keyword Args:
        min_episodes (int, optional): distinct source episodes needed for any guidance.
            Defaults to ``3``.
        full_episodes (int, optional): distinct source episodes for the full strength.
            Defaults to ``6``.
        spread_low, spread_high (float, optional): :math:`d_{low}, d_{high}` (defaults ``0.15``
            and ``0.25``, set from the spreads measured in docs/retrieval.md: the median spread
            is 0.16-0.18 where steering helped and 0.37 in the nominal setting where it hurt).
        action_transform (callable, optional): maps candidate actions to the space the spread
            is measured in (the policy's ``normalize``). Defaults to the identity.
        **kwargs: the :class:`AdaptiveGuidance` parameters (``s_ref``, ``s_scale``, ...).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> memory = SuccessMemory(key_dim=2, horizon=1, action_dim=1)
        >>> memory.extend(torch.eye(2).repeat(2, 1), torch.zeros(4, 1, 1),
        ...               episode=torch.tensor([0, 1, 2, 2]))
        >>> g = EvidenceGuidance(memory, s_ref=0.9, min_episodes=2, full_episodes=3, fixed_t0=0.3)
        >>> td = TensorDict({("rts", "sims"): torch.ones(2, 3),
        ...                  ("rts", "cand_index"): torch.tensor([[0, 1, 2], [2, 3, 0]]),
        ...                  ("rts", "cand_mask"): torch.tensor([[True, True, True], [True, True, False]]),
        ...                  ("rts", "cand_actions"): torch.zeros(2, 3, 1, 1),
        ...                  ("rts", "dtw_r"): torch.zeros(2, 3),
        ...                  ("rts", "has_prior"): torch.tensor([True, True])}, [2])
        >>> td = g(td)
        >>> td["rts", "source_episodes"], td["rts", "has_prior"], td["rts", "t0"]
        (tensor([3, 1]), tensor([ True, False]), tensor([0.3000, 1.0000]))
    """

    @dataclass
    class _AcceptedKeys(AdaptiveGuidance._AcceptedKeys):
        """Keys of :class:`EvidenceGuidance`: those of :class:`AdaptiveGuidance` plus

        Attributes:
            cand_index, cand_actions: memory rows and action windows of the candidates (read).
            steer: optional per-decision switch (read). Defaults to ``("rts", "steer")``.
            evidence, source_episodes: written, ``[B]``.
        """

        cand_index: NestedKey = CAND_INDEX_KEY
        cand_actions: NestedKey = CAND_ACTIONS_KEY
        steer: NestedKey = STEER_KEY
        evidence: NestedKey = EVIDENCE_KEY
        source_episodes: NestedKey = SOURCE_EPISODES_KEY

    _in = ("sims", "cand_mask", "has_prior", "cand_index", "cand_actions")
    _out = ("confidence", "t0", "has_prior", "evidence", "source_episodes")

    def __init__(self, memory: SuccessMemory, *, min_episodes: int = 3, full_episodes: int = 6,
                 spread_low: float = 0.15, spread_high: float = 0.25, action_transform=None,
                 **kwargs) -> None:
        if not isinstance(memory, SuccessMemory):
            raise TypeError(f"EvidenceGuidance: memory must be a SuccessMemory, got {type(memory).__name__}.")
        if not 1 <= int(min_episodes) <= int(full_episodes):
            raise ValueError(
                f"EvidenceGuidance: need 1 <= min_episodes <= full_episodes, got {min_episodes} "
                f"and {full_episodes}."
            )
        if not 0 <= spread_low < spread_high:
            raise ValueError(
                f"EvidenceGuidance: need 0 <= spread_low < spread_high, got {spread_low} and "
                f"{spread_high}."
            )
        super().__init__(**kwargs)
        self.memory = memory
        self.min_episodes, self.full_episodes = int(min_episodes), int(full_episodes)
        self.spread_low, self.spread_high = float(spread_low), float(spread_high)
        self.action_transform = action_transform
        # The RtS policy counts the candidates' source episodes several times per decision
        # (before DTW, for t0_floor, in forward): the last gather of their episode ids (per
        # cand_index tensor and memory size) and the last count (per cand_mask tensor) are kept.
        self._episodes_of = None
        self._count_of = None

    def _candidate_episodes(self, rows: torch.Tensor) -> torch.Tensor:
        """Source episode of every candidate row (``rows`` clipped to valid rows first)."""
        cached = self._episodes_of
        if cached is not None and cached[0] is rows and cached[1] == len(self.memory):
            return cached[2]
        episodes = self.memory.column("episode", rows.clamp_min(0).reshape(-1)).reshape(rows.shape)
        self._episodes_of = (rows, len(self.memory), episodes)
        return episodes

    def _source_episodes(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """(distinct source episodes of the kept candidates ``[B]``, the valid mask)."""
        keys = self.tensor_keys
        mask = tensordict.get(keys.cand_mask)
        rows = tensordict.get(keys.cand_index)
        cached = self._count_of
        if (cached is not None and cached[1] is rows and cached[2] == len(self.memory)
                and (cached[0] is mask or torch.equal(cached[0], mask))):
            return cached[3]  # the same candidates (e.g. none dropped by DTW since)
        episodes, valid = torch.zeros_like(rows), mask
        if rows.numel() and len(self.memory) and bool(mask.any()):
            valid = mask & (rows >= 0)
            episodes = self._candidate_episodes(rows)
        out = distinct_count(episodes, valid), valid
        self._count_of = (mask, rows, len(self.memory), out)
        return out

    def source_episode_count(self, tensordict: TensorDictBase) -> torch.Tensor:
        """``[B]`` distinct source episodes of the candidates kept so far. Filters that only
        drop candidates (DTW) cannot raise it, so a row below ``min_episodes`` gets no prior
        whatever they do: the RtS policy skips the DTW filter and the aggregation there."""
        return self._source_episodes(tensordict)[0]

    def can_steer(self, tensordict: TensorDictBase) -> torch.Tensor:
        """``[B]`` bool: :meth:`source_episode_count` ``>= min_episodes``."""
        return self.source_episode_count(tensordict) >= self.min_episodes

    def t0_floor(self, tensordict: TensorDictBase) -> torch.Tensor:
        r"""``[B]`` a lower bound of the ``t0`` :meth:`forward` will write, whichever of the
        candidates a later filter keeps (see :meth:`AdaptiveGuidance.t0_floor`):
        :math:`1 - \lambda_n (1 - t_0^{floor})` with :math:`\lambda_n` from the distinct source
        episodes of the candidates kept so far (a filter that drops candidates cannot raise
        it), :math:`\lambda_d \le 1` and :math:`t_0^{floor}` the floor of the paper's
        schedule; ``1`` where the steering switch is off.

        Examples:
            >>> import torch
            >>> from tensordict import TensorDict
            >>> memory = SuccessMemory(key_dim=2, horizon=1, action_dim=1)
            >>> memory.extend(torch.eye(2).repeat(2, 1), torch.zeros(4, 1, 1),
            ...               episode=torch.tensor([0, 1, 2, 3]))
            >>> g = EvidenceGuidance(memory, s_ref=0.9, min_episodes=2, full_episodes=5, fixed_t0=0.3)
            >>> td = TensorDict({("rts", "sims"): torch.ones(1, 3),
            ...                  ("rts", "cand_index"): torch.tensor([[0, 1, 2]]),
            ...                  ("rts", "cand_mask"): torch.tensor([[True, True, True]])}, [1])
            >>> g.t0_floor(td)  # 3 episodes: lambda_n = 2/4, so t0 >= 1 - 0.5 * 0.7
            tensor([0.6500])
        """
        if type(self).forward is not EvidenceGuidance.forward:
            return tensordict.get(self.tensor_keys.sims).new_zeros(tensordict.shape[:1])
        floor = self._schedule_floor(tensordict)
        count = self.source_episode_count(tensordict)
        steer = tensordict.get(self.tensor_keys.steer, None)
        if floor.shape == (1,) and floor.device.type == "cpu":
            # one decision: Python numbers (a bound, 3 roundings of forward's float lower)
            steered = steer is None or bool(steer.reshape(-1)[0])
            return floor.new_tensor([self._floor_of_one(count.tolist()[0], floor.tolist()[0],
                                                        steered)])
        strength = evidence_strength(count, min_episodes=self.min_episodes,
                                     full_episodes=self.full_episodes)
        floor = evidence_t0(floor, strength.to(floor.dtype))
        if steer is not None:
            floor = torch.where(steer.reshape(floor.shape).to(torch.bool), floor,
                                torch.ones_like(floor))
        return floor

    def _floor_of_one(self, episodes: int, floor: float, steered: bool) -> float:
        """:meth:`t0_floor` of one decision in Python numbers, from its distinct source
        episodes and the schedule's floor (a bound, 3 roundings of forward's float lower)."""
        strength = _evidence_strength_of_number(episodes, self.min_episodes, self.full_episodes)
        if strength == 0.0 or floor >= 1.0 or not steered:
            return 1.0  # the batched path's exact 1 (no strength, no kept candidate)
        return 1.0 - strength * (1.0 - floor) - 3 * self.ROUNDING_MARGIN

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = self.tensor_keys
        super().forward(tensordict)
        n, mask = self._source_episodes(tensordict)
        self._episodes_of = self._count_of = None  # the decision's last use of them
        actions = tensordict.get(keys.cand_actions)
        if self.action_transform is not None:
            actions = self.action_transform(actions)
        spread = candidate_spread(actions, mask)
        strength = evidence_strength(n, min_episodes=self.min_episodes,
                                     full_episodes=self.full_episodes)
        strength = strength * agreement_strength(spread, low=self.spread_low, high=self.spread_high)
        has = tensordict.get(keys.has_prior) & (strength > 0)
        steer = tensordict.get(keys.steer, None)
        if steer is not None:
            has = has & steer.reshape(has.shape).to(torch.bool)
        t0 = torch.where(has, evidence_t0(tensordict.get(keys.t0), strength), torch.ones_like(strength))
        tensordict.set(keys.has_prior, has)
        tensordict.set(keys.t0, t0)
        tensordict.set(keys.evidence, torch.where(has, strength, torch.zeros_like(strength)))
        tensordict.set(keys.source_episodes, n)
        return tensordict


class PolicyAgreementGate(KeyedModule):
    r"""Steers only towards priors the frozen policy itself finds typical.

    The retrieval key cannot tell situations a few centimetres apart (docs/retrieval.md), so a
    prior may come from another situation; steering towards it then makes the robot worse.
    The frozen policy knows its situation: its mean action :math:`\hat a` for the observation
    (:func:`~rts_torchrl.functional.flow_mean_action`, read at ``mean_action``) comes free
    with the base sampler's first velocity evaluation. A prior from the same situation lies
    about as far from :math:`\hat a` as the policy's own samples do; one from elsewhere
    lies farther. With :math:`\delta` the RMS distance between them
    (:func:`~rts_torchrl.functional.prior_disagreement`, normalised action space):

    .. math::
        \lambda_a = \mathrm{clip}\Big(\frac{\delta_{high} - \delta}{\delta_{high} - \delta_{low}}, 0, 1\Big),
        \qquad t_0' = 1 - \lambda_a (1 - t_0)

    and a decision keeps its prior only where :math:`\lambda_a > 0` and, with ``num_steps``,
    where steering still saves an Euler step (:math:`\lceil t_0' N \rceil < N`), so a
    steered decision never costs more than the base sampler. ``evidence`` (when present) is
    scaled by :math:`\lambda_a`.

    Keyword Args:
        low, high (float, optional): :math:`\delta_{low}, \delta_{high}`. Default to ``0.15``
            (the median distance of the shipped policy's own samples from its mean action)
            and ``0.30`` (twice that).
        num_steps (int, optional): the sampler's Euler steps :math:`N`; ``None`` skips the
            step-saving rule.
        calibrate (int, optional): measure the scale online instead: :math:`\delta_{low}` is
            the median distance of the policy's own unsteered chunks from its mean-action
            estimate over the decisions so far (:meth:`observe`, fed by
            :class:`~rts_torchrl.modules.RetrieveThenSteerPolicy`), :math:`\delta_{high}` that
            times ``high / low``; no prior passes before ``calibrate`` such decisions. ``low``
            and ``high`` (0.15 / 0.30) are the shipped flow policy's measured scale; another
            policy has its own (the diffusion policies here: about 0.26 and 0.50, docs/guide.md).
            Defaults to ``None`` (the fixed ``low`` / ``high``).
        step_count (callable, optional): ``t0 [B] -> [B]`` network evaluations of a chain
            started at ``t0``, for a sampler whose count is not :math:`\lceil t_0 N \rceil`
            (DDIM's nearest grid step, :meth:`~rts_torchrl.modules.PriorGuidedDDIMSampler.start_steps`);
            a step is saved where it is below ``step_count(1)``. Needs ``num_steps``.
        action_transform (callable, optional): maps ``prior`` and ``mean_action`` (environment
            action space) to the space :math:`\delta` is measured in (the policy's
            ``normalize``). Defaults to the identity.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> gate = PolicyAgreementGate(low=0.1, high=0.3, num_steps=10)
        >>> td = TensorDict({("rts", "prior"): torch.zeros(3, 2, 1),
        ...                  ("rts", "mean_action"): torch.tensor([0.05, 0.2, 0.5]).reshape(3, 1, 1).expand(3, 2, 1),
        ...                  ("rts", "has_prior"): torch.tensor([True, True, True]),
        ...                  ("rts", "t0"): torch.full((3,), 0.4)}, [3])
        >>> td = gate(td)
        >>> td["rts", "agreement"], td["rts", "has_prior"], td["rts", "t0"]
        (tensor([0.0500, 0.2000, 0.5000]), tensor([ True,  True, False]), tensor([0.4000, 0.7000, 1.0000]))
    """

    @dataclass
    class _AcceptedKeys:
        r"""Keys of :class:`PolicyAgreementGate`.

        Attributes:
            prior, mean_action: read, ``[B, H, A]`` (environment action space).
            has_prior, t0: read and rewritten, ``[B]``.
            evidence: optional, scaled by the agreement where present.
            agreement: written, :math:`\delta` ``[B]`` (``0`` where no prior came in).
        """

        prior: NestedKey = PRIOR_KEY
        mean_action: NestedKey = MEAN_ACTION_KEY
        has_prior: NestedKey = HAS_PRIOR_KEY
        t0: NestedKey = T0_KEY
        evidence: NestedKey = EVIDENCE_KEY
        agreement: NestedKey = AGREEMENT_KEY

    _in = ("prior", "mean_action", "has_prior", "t0")
    _out = ("has_prior", "t0", "agreement")

    #: the most recent own-chunk distances kept for the online scale
    SPREAD_WINDOW = 1000

    def __init__(self, *, low: float = 0.15, high: float = 0.30, num_steps: int | None = None,
                 action_transform=None, step_count=None, calibrate: int | None = None) -> None:
        owner = "PolicyAgreementGate"
        check_number(low, owner, "low", low=0.0)
        check_number(high, owner, "high", low=0.0)
        if not low < high:
            raise ValueError(f"{owner}: need low < high, got {low} and {high}.")
        if num_steps is not None and int(num_steps) < 1:
            raise ValueError(f"{owner}: num_steps must be >= 1, got {num_steps}.")
        super().__init__()
        self.low, self.high = float(low), float(high)
        if step_count is not None and num_steps is None:
            raise ValueError(f"{owner}: step_count needs num_steps (the chain's full length).")
        if calibrate is not None and (isinstance(calibrate, bool) or int(calibrate) < 1):
            raise ValueError(f"{owner}: calibrate must be None or a number of decisions >= 1, "
                             f"got {calibrate!r}.")
        self.num_steps = None if num_steps is None else int(num_steps)
        self.action_transform = action_transform
        self.step_count = step_count
        self.calibrate = None if calibrate is None else int(calibrate)
        self._spread: list[float] = []
        self._scale: tuple[tuple[float, float, int], tuple[float, float]] | None = None

    def observe(self, chunk: torch.Tensor, mean_action: torch.Tensor) -> None:
        """Records the distances of unsteered chunks ``[B, H, A]`` (the policy's own samples,
        environment action space) from its mean-action estimates ``[B, H, A]``: the online
        scale's data (a no-op without ``calibrate``)."""
        if self.calibrate is None or chunk.shape[0] == 0:
            return
        if self.action_transform is not None:
            chunk, mean_action = self.action_transform(chunk), self.action_transform(mean_action)
        self._spread.extend(prior_disagreement(chunk, mean_action).tolist())
        del self._spread[:-self.SPREAD_WINDOW]
        self._scale = None  # the window changed: scale() takes the median again

    def scale(self) -> tuple[float, float] | None:
        r"""``(low, high)`` in use: the fixed ones, or the online ones (``None`` while fewer
        than ``calibrate`` decisions were observed: no prior passes then).

        Examples:
            >>> gate = PolicyAgreementGate(calibrate=3)
            >>> gate.scale() is None
            True
            >>> gate.observe(torch.zeros(3, 2, 1), torch.tensor([0.2, 0.4, 0.6]).reshape(3, 1, 1).expand(3, 2, 1))
            >>> [round(v, 3) for v in gate.scale()]
            [0.4, 0.8]
        """
        if self.calibrate is None:
            return self.low, self.high
        if len(self._spread) < self.calibrate:
            return None
        # the median of up to SPREAD_WINDOW distances (~50 us) once after each observe(),
        # which drops the cache, not once per prior (the cache also follows the settings)
        settings = (self.low, self.high, self.calibrate)
        if self._scale is None or self._scale[0] != settings:
            low = float(torch.tensor(self._spread).median())
            self._scale = settings, (low, low * self.high / self.low)
        return self._scale[1]

    def saves_a_step(self, t0: torch.Tensor) -> torch.Tensor:
        r"""``[B]`` bool: whether starting at ``t0`` saves an Euler step of ``num_steps``
        (:math:`\lceil t_0 N \rceil < N`; always ``True`` without ``num_steps``).

        The gate's start time :math:`t_0' = 1 - \lambda_a (1 - t_0) \ge t_0` (in float
        arithmetic too for :math:`t_0 \ge 0.5`, where :math:`1 - t_0` is exact; with
        :math:`N \ge 2` a start time that saves no step is above 0.5), so a decision whose
        incoming ``t0``, or a lower bound of it, saves no step is dropped by the gate whatever
        its prior:
        :class:`~rts_torchrl.modules.RetrieveThenSteerPolicy` then skips the stages that
        would build that prior.

        Examples:
            >>> PolicyAgreementGate(num_steps=10).saves_a_step(torch.tensor([0.85, 0.9, 0.95, 1.0]))
            tensor([ True,  True, False, False])
        """
        if self.num_steps is None:
            return torch.ones(t0.shape, dtype=torch.bool, device=t0.device)
        if self.step_count is not None:
            return self.step_count(t0) < self.step_count(torch.ones_like(t0))
        return torch.ceil(t0 * self.num_steps - 1e-6) < self.num_steps

    def saves_a_step_of(self, t0: float, dtype: torch.dtype = torch.float32) -> bool:
        """:meth:`saves_a_step` of one start time of ``dtype`` given as a Python number: for
        float32 and this class's rule, the same float32 arithmetic in numpy scalars (~1 us
        against ~15 us of tensor ops); otherwise (another dtype, ``step_count``, a subclass
        with its own :meth:`saves_a_step`, or one patched on this class) that method on a
        one-element tensor.

        Examples:
            >>> gate = PolicyAgreementGate(low=0.1, high=0.3, num_steps=10)
            >>> [gate.saves_a_step_of(t) for t in (0.3, 0.9, 0.95, 1.0)]
            [True, True, False, False]
        """
        if (dtype != torch.float32 or self.step_count is not None
                or type(self).saves_a_step is not _SHIPPED_SAVES_A_STEP):
            return bool(self.saves_a_step(torch.tensor([t0], dtype=dtype, device="cpu"))[0])
        if self.num_steps is None:
            return True
        start = np.float32(t0) * np.float32(self.num_steps) - np.float32(1e-6)
        return bool(np.ceil(start) < self.num_steps)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = self.tensor_keys
        incoming = tensordict.get(keys.has_prior)
        if not bool(incoming.any()):
            # no prior came in: nothing to measure, the values the full computation gives
            t0 = tensordict.get(keys.t0)
            tensordict.set(keys.t0, torch.ones_like(t0))
            tensordict.set(keys.agreement, torch.zeros_like(t0))
            evidence = tensordict.get(keys.evidence, None)
            if evidence is not None:
                tensordict.set(keys.evidence, torch.zeros_like(evidence))
            return tensordict
        prior, mean = tensordict.get(keys.prior), tensordict.get(keys.mean_action)
        if self.action_transform is not None:
            prior, mean = self.action_transform(prior), self.action_transform(mean)
        delta = prior_disagreement(prior, mean)
        t0, evidence = tensordict.get(keys.t0), tensordict.get(keys.evidence, None)
        if (incoming.shape == (1,) and delta.device.type == "cpu" and delta.dtype == torch.float32
                and t0.dtype == torch.float32 and t0.shape == (1,)
                and (evidence is None or (evidence.dtype == torch.float32
                                          and evidence.shape == (1,)))):
            self._decide_one(tensordict, delta, t0, evidence)  # its prior came in
            return tensordict
        scale = self.scale()
        if scale is None:  # online scale not measured yet: no prior passes
            strength = torch.zeros_like(delta)
        else:
            strength = agreement_strength(delta, low=scale[0], high=scale[1])
        t0 = evidence_t0(t0, strength)
        has = incoming & (strength > 0)
        if self.num_steps is not None:
            has = has & self.saves_a_step(t0)
        tensordict.set(keys.has_prior, has)
        tensordict.set(keys.t0, torch.where(has, t0, torch.ones_like(t0)))
        # a decision that came without a prior has no distance to report
        tensordict.set(keys.agreement, torch.where(incoming, delta, torch.zeros_like(delta)))
        if evidence is not None:
            tensordict.set(keys.evidence, torch.where(has, evidence * strength, torch.zeros_like(evidence)))
        return tensordict

    def _decide_one(self, tensordict: TensorDictBase, delta: torch.Tensor, t0: torch.Tensor,
                    evidence: torch.Tensor | None) -> None:
        """:meth:`forward` of a one-decision batch whose prior came in, after the distance:
        the strength, start time, step rule and evidence in numpy float32 scalars, the same
        IEEE float32 operations as the tensor path (each rounded once), so the same values
        bit for bit with ~15 tensor ops fewer."""
        keys = self.tensor_keys
        f32 = np.float32
        d, start = f32(delta.tolist()[0]), f32(t0.tolist()[0])
        scale = self.scale()
        if scale is None:
            strength = f32(0.0)
        else:  # agreement_strength: (high - d) / (high - low), clipped to [0, 1]
            low, high = scale
            strength = min(max((f32(high) - d) / f32(high - low), f32(0.0)), f32(1.0))
        start = f32(1.0) - strength * (f32(1.0) - start)  # evidence_t0
        has = bool(strength > 0)
        if has and self.num_steps is not None:
            has = self.saves_a_step_of(float(start), torch.float32)
        tensordict.set(keys.has_prior, torch.tensor([has], device=t0.device))
        tensordict.set(keys.t0, t0.new_tensor([float(start) if has else 1.0]))
        tensordict.set(keys.agreement, delta)
        if evidence is not None:
            value = f32(evidence.tolist()[0]) * strength if has else 0.0
            tensordict.set(keys.evidence, evidence.new_tensor([float(value)]))


#: the shipped rule: a subclass's own, or one patched on the class, runs as a tensor op
_SHIPPED_SAVES_A_STEP = PolicyAgreementGate.saves_a_step


class PolicyAgreementFilter(KeyedModule):
    r"""Drops retrieved candidates the frozen policy disagrees with, before DTW and aggregation.

    The candidate-level form of :class:`PolicyAgreementGate`: candidate :math:`i` is kept only
    where :math:`\delta_i = \mathrm{RMS}(a_i - \hat a) < \delta_{high}` (normalised action
    space, :math:`\hat a` the policy's mean action at ``mean_action``), so the elite prior is
    built from windows the policy finds typical here, and a decision whose candidates all
    disagree skips the DTW filter and the aggregation (the base sampler, at its cost).

    Keyword Args:
        high (float, optional): :math:`\delta_{high}`. Defaults to ``0.30``.
        action_transform (callable, optional): as for :class:`PolicyAgreementGate`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> f = PolicyAgreementFilter(high=0.3)
        >>> td = TensorDict({("rts", "cand_actions"): torch.tensor([0.1, 0.5, 0.2]).reshape(1, 3, 1, 1),
        ...                  ("rts", "cand_mask"): torch.tensor([[True, True, False]]),
        ...                  ("rts", "mean_action"): torch.zeros(1, 1, 1)}, [1])
        >>> f(td)["rts", "cand_mask"]
        tensor([[ True, False, False]])
    """

    @dataclass
    class _AcceptedKeys:
        """Keys of :class:`PolicyAgreementFilter`: ``cand_actions`` and ``mean_action`` (read),
        ``cand_mask`` (read and rewritten)."""

        cand_actions: NestedKey = CAND_ACTIONS_KEY
        cand_mask: NestedKey = CAND_MASK_KEY
        mean_action: NestedKey = MEAN_ACTION_KEY

    _in = ("cand_actions", "cand_mask", "mean_action")
    _out = ("cand_mask",)

    def __init__(self, *, high: float = 0.30, action_transform=None) -> None:
        check_number(high, "PolicyAgreementFilter", "high", low=0.0, low_open=True)
        super().__init__()
        self.high = float(high)
        self.action_transform = action_transform

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = self.tensor_keys
        actions, mean = tensordict.get(keys.cand_actions), tensordict.get(keys.mean_action)
        if self.action_transform is not None:
            actions, mean = self.action_transform(actions), self.action_transform(mean)
        delta = prior_disagreement(actions, mean.unsqueeze(-3).expand_as(actions))
        tensordict.set(keys.cand_mask, tensordict.get(keys.cand_mask) & (delta < self.high))
        return tensordict
