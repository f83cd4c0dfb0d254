"""One loader for every frozen policy a deployment can run from a path.

* a file: a :class:`~rts_torchrl.policies.ReferenceVLA` checkpoint (flow or diffusion);
* a directory: a LeRobot pretrained ``DiffusionPolicy`` (what ``rts train-lerobot`` or
  LeRobot's own ``save_pretrained`` writes), wrapped in a
  :class:`~rts_torchrl.policies.LeRobotDiffusionAdapter` (needs the ``lerobot`` extra).
"""

from __future__ import annotations

import json
from pathlib import Path

__all__ = ["load_policy", "policy_chunk_size", "lerobot_config"]


def lerobot_config(path) -> dict | None:
    """The ``config.json`` of the LeRobot pretrained-policy directory ``path`` (a mapping
    with a ``type``), or ``None`` when ``path`` is not one (no file, unreadable, no type).

    Examples:
        >>> lerobot_config("no/such/directory") is None
        True
    """
    p = Path(path) / "config.json"
    try:
        config = json.loads(p.read_text())
    except (OSError, ValueError):
        return None
    return config if isinstance(config, dict) and "type" in config else None


def load_policy(path):
    """The frozen policy stored at ``path`` (see the module docstring).

    Raises:
        FileNotFoundError: nothing at ``path``.
        ValueError: a file that is not a ReferenceVLA checkpoint, or a directory that is not
            a LeRobot ``diffusion`` policy.

    Examples:
        >>> load_policy("no/such/checkpoint.pt")
        Traceback (most recent call last):
        ...
        FileNotFoundError: load_policy: no policy at no/such/checkpoint.pt (a ReferenceVLA checkpoint file or a LeRobot pretrained-policy directory).
    """
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"load_policy: no policy at {path} (a ReferenceVLA checkpoint "
                                "file or a LeRobot pretrained-policy directory).")
    if p.is_dir():
        from rts_torchrl.policies.lerobot_training import load_lerobot_diffusion

        return load_lerobot_diffusion(p)
    from rts_torchrl.policies.reference import ReferenceVLA

    return ReferenceVLA.load(str(p))


def policy_chunk_size(path) -> int | None:
    """The chunk size of the policy at ``path`` read from its configuration alone (no
    weights loaded): a LeRobot directory's ``horizon``; ``None`` for a file (the caller
    reads a ReferenceVLA checkpoint's ``config``) or when the directory does not say."""
    horizon = (lerobot_config(path) or {}).get("horizon")
    return horizon if isinstance(horizon, int) and not isinstance(horizon, bool) else None
