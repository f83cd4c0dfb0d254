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
        ),
    )

Every module declares its keys with ``_AcceptedKeys`` and accepts renames through
``set_keys``.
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


def rename_keys(owner, renames) -> None:
    """Sets ``owner.tensor_keys.<name> = key`` for each rename, checking every name against
    ``owner._AcceptedKeys`` (the ``set_keys`` of RtS modules and transforms).

    Raises:
        ValueError: for a name that is not a field of ``owner._AcceptedKeys``.
    """
    valid = {f.name for f in dataclasses.fields(owner._AcceptedKeys)}
    for name, value in renames.items():
        if name not in valid:
            raise ValueError(
                f"{type(owner).__name__}.set_keys: {name!r} is not one of its keys; "
                f"valid keys are {sorted(valid)}."
            )
        setattr(owner.tensor_keys, name, value)
