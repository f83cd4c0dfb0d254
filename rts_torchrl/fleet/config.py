"""Settings of ``rts fleet``: the deployment settings plus the fleet's."""

from __future__ import annotations

from dataclasses import dataclass, field

from rts_torchrl.deploy.config import DeployConfig, LatencyConfig, _fail

__all__ = ["FleetConfig", "SCOPES", "ROBOT_SEED_STRIDE"]

#: ``fleet``: one memory every robot commits to and retrieves from; ``task``: the same memory,
#: each robot retrieving only its own task's entries (``rts.same_task``); ``robot``: each
#: robot its own (isolated) memory, on the same host
SCOPES = ("fleet", "task", "robot")
#: robot ``r`` deploys with ``seed + ROBOT_SEED_STRIDE * r`` (its restart ``a`` adds ``100 a``)
ROBOT_SEED_STRIDE = 1000


@dataclass
class FleetConfig(DeployConfig):
    """Everything ``rts fleet`` runs: ``robots`` robots deploy the RtS arm of
    :class:`~rts_torchrl.deploy.config.DeployConfig` at once, on Ray, with one success memory
    hosted for all of them (``scope=fleet``) or one per robot (``scope=robot``).

    ``episodes`` counts per robot; robot ``r`` runs with ``seed + 1000 r`` (the same seeds
    in both scopes, so the scopes pair robot by robot, episode by episode). ``memory.dir``
    is where the host persists the memory (default ``{out_dir}/memory``); reusing it
    continues that memory.

    Attributes:
        robots: robots of the fleet.
        scope: ``fleet`` (one shared memory), ``task`` (shared, each robot retrieving only
            entries of its ``env.task``) or ``robot`` (one memory per robot).
        address: a running Ray cluster to join (``ray.init(address=...)``, e.g. ``auto``);
            ``None`` starts a local Ray instance for the run.
        cpus: CPUs of the local Ray instance (``None``: Ray's default, every core).
        restarts: times a robot whose process died is restarted (it loses its unfinished
            episode and runs its remaining episodes with a fresh seed); past them the fleet
            finishes without it, saying so.
        commit_timeout_s: how long a robot waits at an episode's end for the host's
            acknowledgement before going on (the commit is retried in the background).

    Examples:
        >>> cfg = FleetConfig(robots=2, episodes=3)
        >>> cfg.arms, cfg.scope, cfg.out_dir
        (['rts'], 'fleet', 'outputs/fleet')
        >>> FleetConfig(scope="team")
        Traceback (most recent call last):
        ...
        ValueError: rts fleet: scope must be one of ['fleet', 'task', 'robot'], got 'team'.
    """

    episodes: int = 20
    arms: list[str] = field(default_factory=lambda: ["rts"])
    out_dir: str = "outputs/fleet"
    latency: LatencyConfig = field(default_factory=lambda: LatencyConfig(decisions=0))
    report: bool = False
    robots: int = 4
    scope: str = "fleet"
    address: str | None = None
    cpus: int | None = None
    restarts: int = 1
    commit_timeout_s: float = 5.0

    _owner = "rts fleet"

    def __post_init__(self) -> None:
        super().__post_init__()
        owner = self._owner
        if self.arms != ["rts"]:
            _fail(owner, f"a fleet deploys the RtS arm (arms=[rts]), got {self.arms}; the "
                         "frozen base needs no memory: rts deploy arms=[base].")
        if isinstance(self.robots, bool) or not isinstance(self.robots, int) or self.robots < 1:
            _fail(owner, f"robots must be an integer >= 1, got {self.robots!r}.")
        if self.scope not in SCOPES:
            _fail(owner, f"scope must be one of {list(SCOPES)}, got {self.scope!r}.")
        if isinstance(self.restarts, bool) or not isinstance(self.restarts, int) or \
                not 0 <= self.restarts <= 9:
            _fail(owner, f"restarts must be an integer in [0, 9] (attempt a of robot r deploys "
                         f"with seed + 1000 r + 100 a), got {self.restarts!r}.")
        if self.cpus is not None and (isinstance(self.cpus, bool) or not isinstance(self.cpus, int)
                                      or self.cpus < 1):
            _fail(owner, f"cpus must be an integer >= 1 or null, got {self.cpus!r}.")
        if self.address is not None and self.cpus is not None:
            _fail(owner, "cpus sizes the local Ray instance; a joined cluster (address=...) "
                         "has its own: drop one of them.")
        if self.scope == "task":
            self.rts.same_task = True
        if not float(self.commit_timeout_s) > 0:
            _fail(owner, f"commit_timeout_s must be > 0, got {self.commit_timeout_s!r}.")
        if self.seed + ROBOT_SEED_STRIDE * self.robots > 2**31 - 1:
            _fail(owner, f"seed {self.seed} leaves no room for {self.robots} robot seeds "
                         f"(seed + {ROBOT_SEED_STRIDE} r); pick a smaller seed.")
