"""TensorDict keys of Retrieve-then-Steer.

RtS reads the canonical VLA keys of :mod:`torchrl.data.vla.schema` and writes its own
entries under the ``"rts"`` namespace::

    TensorDict(
        observation: {image: {<camera>: [*B, C, H, W]}, state: [*B, S]},   # TorchRL VLA schema
        language_instruction: str,
        vla_action: {chunk: float [*B, H, A]},                           # the sampled chunk
        rts: TensorDict(
            tokens: float [*B, V, h, w, C],    # visual patch tokens from the frozen encoder
            key: float [*B, D],                # retrieval key (unit norm)
            sims: float [*B, K],               # cosine similarity of each candidate
            cand_index: long [*B, K],          # memory rows of the candidates
            cand_actions: float [*B, K, H, A], # their executed action windows
            cand_mask: bool [*B, K],           # passed the similarity gate (then DTW)
            dtw_r: float [*B, K],              # DTW inconsistency score r_i
            weights: float [*B, K],            # aggregation weights w_i
            prior: float [*B, H, A],           # elite prior (environment action space)
            has_prior: bool [*B],              # a prior was built
            confidence: float [*B],            # c = alpha s~ - beta sigma_DTW
            t0: float [*B],                    # sampler start time (1 = base sampler)
            noise: float [*B, H, A],           # optional input: the sampler's initial noise
            latency: float64 [*B],             # wall-clock seconds of the decision (deploy)
        ),
    )

Every module declares its keys with ``_AcceptedKeys`` and accepts renames through
``set_keys``; a composite (:class:`~rts_torchrl.modules.RetrieveThenSteerPolicy`, the deployed
actor) forwards them to its parts, so read keys from a module's ``tensor_keys`` rather than
from these constants when the module may have been renamed.
"""

from __future__ import annotations

import dataclasses

from torchrl.data.vla.schema import (
    ACTION_CHUNK_KEY,
    IMAGE_KEY,
    INSTRUCTION_KEY,
    STATE_KEY,
)

__all__ = [
    "ACTION_CHUNK_KEY",
    "IMAGE_KEY",
    "INSTRUCTION_KEY",
    "STATE_KEY",
    "RTS_KEY",
    "TOKENS_KEY",
    "KEY_KEY",
    "SIMS_KEY",
    "CAND_INDEX_KEY",
    "CAND_ACTIONS_KEY",
    "CAND_MASK_KEY",
    "DTW_R_KEY",
    "WEIGHTS_KEY",
    "PRIOR_KEY",
    "HAS_PRIOR_KEY",
    "CONFIDENCE_KEY",
    "T0_KEY",
    "NOISE_KEY",
    "LATENCY_KEY",
    "STEER_KEY",
    "EVIDENCE_KEY",
    "SOURCE_EPISODES_KEY",
    "MEAN_ACTION_KEY",
    "AGREEMENT_KEY",
    "rename_keys",
]

RTS_KEY = "rts"
TOKENS_KEY = (RTS_KEY, "tokens")
KEY_KEY = (RTS_KEY, "key")
SIMS_KEY = (RTS_KEY, "sims")
CAND_INDEX_KEY = (RTS_KEY, "cand_index")
CAND_ACTIONS_KEY = (RTS_KEY, "cand_actions")
CAND_MASK_KEY = (RTS_KEY, "cand_mask")
DTW_R_KEY = (RTS_KEY, "dtw_r")
WEIGHTS_KEY = (RTS_KEY, "weights")
PRIOR_KEY = (RTS_KEY, "prior")
HAS_PRIOR_KEY = (RTS_KEY, "has_prior")
CONFIDENCE_KEY = (RTS_KEY, "confidence")
T0_KEY = (RTS_KEY, "t0")
#: optional initial noise of the sampler ``[*B, H, A]`` (normalised action space)
NOISE_KEY = (RTS_KEY, "noise")
#: wall-clock seconds of the decision (policy call) that produced a step's action
LATENCY_KEY = (RTS_KEY, "latency")
#: per-decision steering switch ``bool [*B]`` written by the env's ``SteeringGuard``: ``False``
#: means the episode runs the frozen base sampler (exploration or back-off)
STEER_KEY = (RTS_KEY, "steer")
#: guidance strength lambda in [0, 1] from the evidence (``EvidenceGuidance``)
EVIDENCE_KEY = (RTS_KEY, "evidence")
#: distinct successful source episodes among the kept candidates (``EvidenceGuidance``)
SOURCE_EPISODES_KEY = (RTS_KEY, "source_episodes")
#: the frozen policy's own mean-action estimate ``[*B, H, A]`` for the decision (environment
#: action space), from its first velocity evaluation (``PolicyAgreementGate``)
MEAN_ACTION_KEY = (RTS_KEY, "mean_action")
#: RMS distance between the prior and the policy's mean action ``[*B]`` (normalised space)
AGREEMENT_KEY = (RTS_KEY, "agreement")


def rename_keys(owner, renames) -> None:
    """Sets ``owner.tensor_keys.<name> = key`` for each rename, checking every name against
    ``owner._AcceptedKeys`` (the ``set_keys`` of RtS modules and transforms).

    Every name is checked before anything changes. As in TorchRL's ``LossModule.set_keys``, a
    value of ``None`` restores the field's default.

    Raises:
        ValueError: for a name that is not a field of ``owner._AcceptedKeys``.

    Examples:
        >>> from rts_torchrl.modules import RetrievalKeyEncoder
        >>> enc = RetrievalKeyEncoder()
        >>> rename_keys(enc, {"key": ("my", "key")})
        >>> enc.tensor_keys.key
        ('my', 'key')
        >>> rename_keys(enc, {"key": None})
        >>> enc.tensor_keys.key
        ('rts', 'key')
    """
    fields = {f.name: f for f in dataclasses.fields(owner._AcceptedKeys)}
    unknown = [name for name in renames if name not in fields]
    if unknown:
        raise ValueError(
            f"{type(owner).__name__}.set_keys: {unknown[0]!r} is not one of its keys; "
            f"valid keys are {sorted(fields)}."
        )
    for name, value in renames.items():
        if value is None:
            value = _default(fields[name])
        setattr(owner.tensor_keys, name, value)


def _default(field: dataclasses.Field):
    if field.default is not dataclasses.MISSING:
        return field.default
    if field.default_factory is not dataclasses.MISSING:
        return field.default_factory()
    return None
