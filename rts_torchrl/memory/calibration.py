"""Proposes the similarity gate and confidence scale from a memory's own keys.

The paper's :math:`\\gamma_{sim} = 0.9992`, :math:`s_{scale} = 5 \\times 10^{-4}` suit
pi0-sized keys only: the similarity range of a key depends on the encoder. This helper
looks at how similar each stored entry is to its nearest entries *of other episodes*
(the situation at deployment time) and places the gate and scale on that distribution.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from rts_torchrl.functional import cosine_topk

__all__ = ["SimilarityCalibration", "calibrate_similarity"]


@dataclass
class SimilarityCalibration:
    """Proposed retrieval gate and confidence parameters."""

    gamma_sim: float  #: similarity threshold (a low quantile of cross-episode top-k sims)
    s_ref: float  #: reference similarity of the confidence (set to gamma_sim, as the paper)
    s_scale: float  #: similarity scale: half the inter-quartile range of those sims
    quantiles: dict[str, float]  #: the quantiles the proposal was read from
    num_queries: int  #: entries used as queries


def calibrate_similarity(
    memory,
    *,
    k: int = 10,
    max_queries: int = 512,
    gate_quantile: float = 0.25,
    seed: int = 0,
) -> SimilarityCalibration:
    """Proposes ``gamma_sim``, ``s_ref`` and ``s_scale`` for a :class:`SuccessMemory`.

    For up to ``max_queries`` stored entries, the top-``k`` similarities to entries of other
    episodes are collected. ``gamma_sim`` is their ``gate_quantile`` quantile, ``s_ref =
    gamma_sim``, and ``s_scale`` is half their inter-quartile range, so that a typical match
    has :math:`\\tilde s \\approx 1` and the upper quartile :math:`\\tilde s \\approx 2`.

    Args:
        memory (SuccessMemory): a memory holding entries of at least two episodes.

    Keyword Args:
        k (int, optional): neighbours per query, as used at deployment. Defaults to ``10``.
        max_queries (int, optional): entries sampled as queries. Defaults to ``512``.
        gate_quantile (float, optional): quantile giving ``gamma_sim``. Defaults to ``0.25``.
        seed (int, optional): seed of the query sample. Defaults to ``0``.

    Raises:
        ValueError: if the memory holds fewer than two episodes.

    Examples:
        >>> import torch
        >>> from rts_torchrl.memory import SuccessMemory
        >>> g = torch.Generator().manual_seed(0)
        >>> memory = SuccessMemory(key_dim=8, horizon=2, action_dim=1)
        >>> base = torch.randn(8, generator=g)
        >>> for ep in range(4):
        ...     keys = base + 0.1 * torch.randn(20, 8, generator=g)
        ...     memory.extend(keys, torch.zeros(20, 2, 1), episode=ep)
        >>> cal = calibrate_similarity(memory, k=5)
        >>> 0.9 < cal.gamma_sim < cal.quantiles["q75"] <= 1.0 and cal.s_scale > 0
        True
    """
    if not 0.0 < gate_quantile < 1.0:
        raise ValueError(f"calibrate_similarity: gate_quantile must be in (0, 1), got {gate_quantile}.")
    n = len(memory)
    if n == 0:
        raise ValueError("calibrate_similarity: the memory is empty.")
    data = memory.get(slice(0, n))
    episodes = data.get("episode")
    if episodes.unique().numel() < 2:
        raise ValueError(
            "calibrate_similarity: needs entries from at least two episodes (cross-episode "
            "similarities are what deployment sees); commit more episodes first."
        )
    keys = data.get("key")
    gen = torch.Generator().manual_seed(seed)
    rows = torch.randperm(n, generator=gen)[:max_queries]
    sims = []
    for row in rows.tolist():
        other = episodes != episodes[row]
        s, _, mask = cosine_topk(keys[row : row + 1], keys, k, valid=other, normalized=True)
        sims.append(s[mask])
    values = torch.cat(sims).double()
    q = torch.quantile(values, torch.tensor([gate_quantile, 0.25, 0.5, 0.75], dtype=values.dtype))
    gamma = float(q[0])
    scale = max(float(q[3] - q[1]) / 2.0, 1e-6)
    return SimilarityCalibration(
        gamma_sim=gamma,
        s_ref=gamma,
        s_scale=scale,
        quantiles={"gate": gamma, "q25": float(q[1]), "q50": float(q[2]), "q75": float(q[3])},
        num_queries=int(rows.numel()),
    )
