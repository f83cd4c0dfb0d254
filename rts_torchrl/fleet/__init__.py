"""Fleets: many robots deploying with one shared success memory (on Ray).

:class:`SuccessMemoryHost` holds the fleet's persisted memory and writes every robot's
verified episodes exactly once; each robot retrieves from a :class:`FleetMemoryReplica` kept
in sync from the host's commits (:class:`FleetMemorySync` applies them between decisions);
:func:`run_fleet` (``rts fleet``) runs N robots as Ray actors. See ``docs/fleet.md``.
"""

from rts_torchrl.fleet.host import SuccessMemoryHost, episode_payload
from rts_torchrl.fleet.replica import FleetMemoryReplica, FleetMemorySync, call_host

__all__ = ["SuccessMemoryHost", "FleetMemoryReplica", "FleetMemorySync", "episode_payload",
           "call_host"]
