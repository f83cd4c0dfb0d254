"""Exact cosine-similarity retrieval with a similarity gate (Sec. 3.2)."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from rts_torchrl.functional._checks import check_finite

__all__ = ["cosine_topk", "gate_topk", "projection_matrix", "project_keys", "float16_codes",
           "float16_score_bound"]


def cosine_topk(
    query: Tensor,
    keys: Tensor,
    k: int,
    threshold: float = float("-inf"),
    valid: Tensor | None = None,
    *,
    normalized: bool = False,
) -> tuple[Tensor, Tensor, Tensor]:
    r"""Top-``k`` entries by cosine similarity, gated by a similarity threshold.

    .. math::

        s_i = \frac{\langle k_t, k_i \rangle}{\lVert k_t \rVert_2 \lVert k_i \rVert_2}

    Args:
        query (Tensor): ``[B, D]`` query keys.
        keys (Tensor): ``[N, D]`` memory keys.
        k (int): number of candidates per query.
        threshold (float, optional): :math:`\gamma_{sim}`; candidates with ``s < threshold``
            are masked out. Defaults to ``-inf`` (no gate).
        valid (Tensor, optional): ``[N]`` boolean mask of usable memory rows.

    Keyword Args:
        normalized (bool, optional): whether ``query`` and ``keys`` are already
            L2-normalised (skips one pass over the memory). Defaults to ``False``.

    Returns:
        ``(sims [B, k], indices [B, k], mask [B, k])`` sorted by decreasing similarity.
        Where ``N < k`` (or fewer rows are valid) the missing slots hold ``sims = -inf``,
        ``indices = 0`` and ``mask = False``; ``mask`` is also ``False`` where
        ``sims < threshold``.

    Raises:
        ValueError: for mismatched shapes, ``k < 1``, a NaN ``threshold``, a NaN/Inf
            query, or a NaN/Inf key among the usable rows (found at no extra pass: a
            non-finite key gives a NaN similarity, which ``topk`` ranks first).

    Examples:
        >>> import torch
        >>> keys = torch.tensor([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
        >>> sims, idx, mask = cosine_topk(torch.tensor([[1.0, 0.0]]), keys, k=4, threshold=0.5)
        >>> idx.tolist(), mask.tolist()
        ([[0, 2, 1, 0]], [[True, True, False, False]])
        >>> sims[0, :3]
        tensor([1.0000, 0.7071, 0.0000])
    """
    if query.ndim != 2 or keys.ndim != 2 or query.shape[-1] != keys.shape[-1]:
        raise ValueError(
            "cosine_topk: expected query [B, D] and keys [N, D] with the same D, got "
            f"{tuple(query.shape)} and {tuple(keys.shape)}."
        )
    if k < 1:
        raise ValueError(f"cosine_topk: k must be >= 1, got {k}.")
    if threshold != threshold:
        raise ValueError("cosine_topk: threshold must not be NaN (use -inf for no gate).")
    check_finite(query, "cosine_topk", "query")
    return _cosine_topk(query, keys, k, threshold, valid, normalized=normalized)


def _cosine_topk(query: Tensor, keys: Tensor, k: int, threshold: float, valid: Tensor | None,
                 *, normalized: bool) -> tuple[Tensor, Tensor, Tensor]:
    """:func:`cosine_topk` on arguments its caller has checked (shapes, ``k``, the threshold
    and a finite query); the keys are checked here, at no extra pass."""
    batch, n = query.shape[0], keys.shape[0]
    if not normalized:
        query = torch.nn.functional.normalize(query, dim=-1)
        keys = torch.nn.functional.normalize(keys, dim=-1)
    keys = keys.to(query.dtype)
    # One query is a matrix-vector pass over the memory; several queries run faster as
    # keys @ query.T (a tall-skinny product) than as query @ keys.T.
    sims_all = query @ keys.T if batch == 1 else (keys @ query.T).T
    if valid is not None:
        sims_all = sims_all.masked_fill(~valid.to(torch.bool), float("-inf"))
    k_eff = min(k, n)
    if k_eff > 0:
        sims, indices = sims_all.topk(k_eff, dim=-1)
    else:
        sims = sims_all.new_empty(batch, 0)
        indices = torch.empty(batch, 0, dtype=torch.long, device=query.device)
    if k_eff > 0 and not math.isfinite(sims[:, 0].sum().item()):
        bad = torch.isnan(sims) | torch.isposinf(sims)
        if bool(bad.any()):
            rows = sorted(set(indices[bad].tolist()))
            raise ValueError(
                f"cosine_topk: keys must be finite, but rows {rows[:10]} hold NaN/Inf values "
                "(they give NaN similarities)."
            )
    return gate_topk(sims, indices, k, threshold)


def gate_topk(sims: Tensor, indices: Tensor, k: int,
              threshold: float = float("-inf")) -> tuple[Tensor, Tensor, Tensor]:
    """The ``(sims, indices, mask)`` contract of :func:`cosine_topk` from ``[B, n]`` ranked
    candidates (any search's): cut or padded to ``k`` (``sims = -inf``, ``indices = 0``,
    ``mask = False`` in missing slots), ``mask = False`` below ``threshold``.

    Examples:
        >>> sims, idx, mask = gate_topk(torch.tensor([[0.9, 0.2]]), torch.tensor([[4, 7]]), 3, 0.5)
        >>> idx.tolist(), mask.tolist()
        ([[4, 7, 0]], [[True, False, False]])
    """
    batch, n = sims.shape
    if n < k:
        sims = torch.cat([sims, sims.new_full((batch, k - n), float("-inf"))], dim=-1)
        indices = torch.cat([indices, indices.new_zeros(batch, k - n)], dim=-1)
    sims, indices = sims[:, :k], indices[:, :k]
    if batch == 1 and all(map(math.isfinite, sims.tolist()[0])):
        # one query with k finite candidates (a decision's retrieval): the same result
        # without the finiteness ops (~25 us of small tensor ops)
        return sims, indices, sims >= threshold
    finite = torch.isfinite(sims)
    mask = finite if threshold == float("-inf") else finite & (sims >= threshold)
    return sims, indices.masked_fill(~finite, 0), mask


def projection_matrix(in_dim: int, out_dim: int, seed: int = 0) -> Tensor:
    r"""A fixed random projection ``[out_dim, in_dim]`` with orthonormal rows.

    The rows are the first ``out_dim`` columns of the ``Q`` factor of a Gaussian
    ``[in_dim, out_dim]`` matrix drawn from ``torch.Generator().manual_seed(seed)``, so the
    same ``(in_dim, out_dim, seed)`` always gives the same matrix on every machine. Scaled by
    :math:`\sqrt{D / d}`, a unit key keeps its norm in expectation and, by the
    Johnson-Lindenstrauss lemma, cosine similarities are preserved up to
    :math:`O(\sqrt{(1 - s^2) / d})`; :func:`project_keys` renormalises anyway.

    Args:
        in_dim (int): ``D``, the size of the full key.
        out_dim (int): ``d <= D``, the size of the compact key.
        seed (int, optional): seed of the Gaussian draw. Defaults to ``0``.

    Returns:
        ``[out_dim, in_dim]`` float32 matrix with ``P P^T = (D / d) I``.

    Raises:
        ValueError: unless ``1 <= out_dim <= in_dim``.

    Examples:
        >>> p = projection_matrix(8, 3)
        >>> torch.allclose(p @ p.T, torch.eye(3) * 8 / 3, atol=1e-5)
        True
    """
    in_dim, out_dim = int(in_dim), int(out_dim)
    if not 1 <= out_dim <= in_dim:
        raise ValueError(
            f"projection_matrix: out_dim must be in [1, in_dim={in_dim}], got {out_dim}."
        )
    gen = torch.Generator().manual_seed(int(seed))
    gauss = torch.randn(in_dim, out_dim, generator=gen, dtype=torch.float64)
    q, r = torch.linalg.qr(gauss)
    q = q * torch.sign(torch.diagonal(r))  # a unique Q (positive diagonal of R)
    return (q.T * math.sqrt(in_dim / out_dim)).to(torch.float32).contiguous()


def project_keys(keys: Tensor, matrix: Tensor) -> Tensor:
    r"""Compact unit keys :math:`\hat k = P k / \lVert P k \rVert_2`.

    Args:
        keys (Tensor): ``[*B, D]`` keys.
        matrix (Tensor): ``[d, D]`` projection (:func:`projection_matrix`).

    Returns:
        ``[*B, d]`` L2-normalised keys, in the dtype of ``keys``.

    Examples:
        >>> keys = torch.nn.functional.normalize(torch.randn(4, 64), dim=-1)
        >>> project_keys(keys, projection_matrix(64, 16)).norm(dim=-1)
        tensor([1.0000, 1.0000, 1.0000, 1.0000])
    """
    if keys.shape[-1] != matrix.shape[-1]:
        raise ValueError(
            f"project_keys: keys have size {keys.shape[-1]} but the projection takes "
            f"{matrix.shape[-1]} ([d, D] = {tuple(matrix.shape)})."
        )
    out = keys @ matrix.to(keys).T
    return torch.nn.functional.normalize(out, dim=-1)


def float16_codes(rows: Tensor) -> tuple[Tensor, Tensor]:
    r"""The float16 copy of ``rows [N, D]`` (float32) and what it loses per row.

    .. math::

        h_i = \mathrm{fp16}(x_i), \qquad e_i = \lVert x_i - h_i \rVert_2

    Returns:
        ``(codes [N, D] float16, errors [N] float32)``: ``errors`` is :math:`e_i`, rounded up
        by a relative ``1e-5`` so float rounding cannot make it an underestimate (a row
        outside float16's range gets an infinite error).

    Examples:
        >>> codes, errors = float16_codes(torch.tensor([[0.5, -1.0, 0.25], [0.1, 0.2, 0.3]]))
        >>> codes.dtype, errors[0].item(), bool(0 < errors[1] < 1e-4)
        (torch.float16, 0.0, True)
    """
    codes = rows.half()
    errors = (rows - codes.float()).norm(dim=-1) * (1.0 + 1e-5)
    return codes, torch.where(torch.isfinite(codes).all(-1), errors, float("inf"))


def float16_score_bound(errors: Tensor, dim: int, query_norm: float = 1.0,
                        key_norm: Tensor | float = 1.0) -> Tensor:
    r"""``[N]`` bounds of how far a float16 score (:func:`float16_codes` keys, summed in
    float) can lie from the float32 inner product of the float32 rows.

    With :math:`x = h + e`, both sums in float (each within :math:`\gamma_D = D u (1 + 10^{-2})`,
    :math:`u = 2^{-24}`, of its exact value times the norms) and Cauchy-Schwarz on
    :math:`q \cdot e`:

    .. math::

        |\mathrm{fl}(q \cdot x) - \mathrm{fl}(q \cdot h)| \le \lVert q \rVert \big(\lVert e \rVert
        + \gamma_D (2 \lVert x \rVert + \lVert e \rVert)\big) + 10^{-7}.

    ``key_norm`` (``[N]`` or one number) and ``query_norm`` are :math:`\lVert x \rVert` and
    :math:`\lVert q \rVert` (or upper bounds of them).

    Examples:
        >>> [round(b, 7) for b in float16_score_bound(torch.tensor([0.0, 1e-3]), dim=4).tolist()]
        [6e-07, 0.0010006]
    """
    gamma = dim * 2.0**-24 * 1.01
    return query_norm * (errors + gamma * (2.0 * key_norm + errors)) + 1e-7
