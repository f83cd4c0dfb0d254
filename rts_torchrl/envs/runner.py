"""The one episode loop: seeded episodes through TorchRL's :class:`~torchrl.collectors.Collector`.

Every command runs episodes here. The seeding convention is TorchRL's: the env (batch) is
seeded once with ``seed`` (``env.set_seed(seed)``) and every reset draws the next initial
state from its stream, so episode ``k`` of environment ``b`` starts from the same state in
every command and arm run with the same ``seed`` — ``rts evaluate seed=S`` and the base arm
of ``rts deploy seed=S`` see the same layouts. (The env draws from its stream only at reset,
so the episodes before ``k`` do not change where episode ``k`` starts.)
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.collectors import Collector
from torchrl.envs import EnvBase, InitTracker, TransformedEnv
from torchrl.envs.transforms import Compose

from rts_torchrl.envs.episodes import EpisodeRecord, EpisodeStatistics

__all__ = ["EpisodeRun", "run_episodes", "DemonstratorActor"]


@dataclass
class EpisodeRun:
    """What :func:`run_episodes` returns.

    ``records`` holds one :class:`EpisodeRecord` per recorded episode, in order of
    completion; ``rollouts`` (only with ``keep``) the kept entries of each recorded episode's
    steps, ``[T]`` TensorDicts in the same order.
    """

    records: list[EpisodeRecord]
    rollouts: list[TensorDictBase] = field(default_factory=list)


class DemonstratorActor(TensorDictModuleBase):
    """Runs a :class:`~rts_torchrl.envs.scripted.Demonstrator` (``reset(td, seed=)``,
    ``td -> action``) as a TorchRL actor: ``reset`` is called on the first step of every
    episode (the env needs an :class:`~torchrl.envs.InitTracker`, which :func:`run_episodes`
    adds).

    Args:
        demonstrator: a scripted policy with ``reset(td, *, seed=None)`` and
            ``__call__(td) -> action``.

    Keyword Args:
        seed (int, optional): the episode's env seed, for demonstrators that re-run the
            episode from it (joint replays, scripted failures). Such a demonstrator runs one
            episode per seed: a second episode raises. Defaults to ``None``.
        action_key (NestedKey, optional): where the action is written. Defaults to ``"action"``.
        init_key (NestedKey, optional): InitTracker's entry. Defaults to ``"is_init"``.
    """

    def __init__(self, demonstrator, *, seed: int | None = None, action_key: NestedKey = "action",
                 init_key: NestedKey = "is_init") -> None:
        if not (callable(demonstrator) and callable(getattr(demonstrator, "reset", None))):
            raise TypeError(
                "DemonstratorActor: the demonstrator must define reset(td) and __call__(td) -> "
                f"action, got {type(demonstrator).__name__}."
            )
        super().__init__()
        self.demonstrator = demonstrator
        self.seed = seed
        self.episodes = 0
        self.action_key, self.init_key = action_key, init_key
        self.in_keys, self.out_keys = [init_key], [action_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_dims:
            raise ValueError(
                "DemonstratorActor: scripted demonstrators drive one unbatched env, got "
                f"batch_size={tuple(tensordict.batch_size)}."
            )
        if bool(tensordict.get(self.init_key)):
            if self.seed is not None and self.episodes:
                raise ValueError(
                    f"DemonstratorActor: the demonstrator was seeded for one episode (seed="
                    f"{self.seed}); run one episode per seed (run_episodes(..., "
                    "episodes_per_env=1, seed=seed))."
                )
            self.demonstrator.reset(tensordict, seed=self.seed)
            self.episodes += 1
        tensordict.set(self.action_key, self.demonstrator(tensordict))
        return tensordict


def run_episodes(
    env: EnvBase,
    actor: Callable[[TensorDictBase], TensorDictBase],
    *,
    episodes_per_env: int,
    seed: int | None,
    statistics: EpisodeStatistics | None = None,
    num_stages: int | None = None,
    arm: str = "",
    on_episode: Callable[[EpisodeRecord], None] | None = None,
    keep: Sequence[NestedKey] | None = None,
    max_batches: int | None = None,
) -> EpisodeRun:
    """Runs ``actor`` on ``env`` until every environment of the batch finished
    ``episodes_per_env`` episodes.

    The env is seeded once with ``seed``; an :class:`~torchrl.envs.InitTracker` and the
    :class:`EpisodeStatistics` transform are added on top of it (the env itself is not
    modified), then a :class:`~torchrl.collectors.Collector` steps it one decision per env
    per batch.

    Args:
        env: the env (batched or not); its own transforms (memory writer, video recorder)
            run before the statistics.
        actor: a TensorDict module writing ``"action"``.

    Keyword Args:
        episodes_per_env (int): episodes recorded per environment of the batch.
        seed (int or None): the env seed (see the module docstring for the convention);
            ``None`` continues the env's current stream.
        statistics (EpisodeStatistics, optional): a prepared statistics transform (e.g. one
            the memory writer reports commits to); built from ``num_stages`` / ``arm`` /
            ``on_episode`` when not given.
        num_stages (int, optional): the task's final stage (needed without ``statistics``).
        keep (sequence of NestedKey, optional): entries of every step to keep per recorded
            episode (``EpisodeRun.rollouts``), e.g. ``["action", ("next", "observation",
            "state")]``.
        max_batches (int, optional): a safety cap on collector batches.

    Returns:
        EpisodeRun: the records (and rollouts) of the recorded episodes.

    Examples:
        >>> import torch
        >>> from tensordict.nn import TensorDictModule
        >>> from rts_torchrl.envs import AlohaBimanualEnv
        >>> env = AlohaBimanualEnv("transfer_cube", cameras=(), max_steps=3)
        >>> still = TensorDictModule(lambda s: torch.zeros(14), in_keys=[("observation", "state")],
        ...                          out_keys=["action"])
        >>> run = run_episodes(env, still, episodes_per_env=2, seed=0, num_stages=4,
        ...                    keep=["action"])
        >>> [r.control_steps for r in run.records], run.rollouts[0]["action"].shape
        ([3, 3], torch.Size([3, 14]))
        >>> again = run_episodes(env, still, episodes_per_env=1, seed=0, num_stages=4)
        >>> again.records[0].initial_state == run.records[0].initial_state
        True
    """
    if int(episodes_per_env) < 1:
        raise ValueError(f"run_episodes: episodes_per_env must be >= 1, got {episodes_per_env!r}.")
    episodes_per_env = int(episodes_per_env)
    if statistics is None:
        if num_stages is None:
            raise ValueError("run_episodes: pass num_stages (the task's final stage) or statistics.")
        statistics = EpisodeStatistics(num_stages=num_stages, arm=arm, on_episode=on_episode)
    statistics.episodes_per_env = episodes_per_env
    if seed is not None:
        env.set_seed(int(seed))
    wrapped = TransformedEnv(env, Compose(InitTracker(), statistics), auto_unwrap=False)
    num_envs = max(1, env.batch_size.numel())
    collector = Collector(
        wrapped, actor, frames_per_batch=num_envs, total_frames=-1, trust_policy=True,
        use_buffers=False, auto_register_policy_transforms=False,
    )
    steps: dict[int, list[TensorDictBase]] = {b: [] for b in range(num_envs)}
    kept: list[tuple[int, int, TensorDictBase]] = []  # (env, env_episode, rollout)
    finished = [0] * num_envs
    try:
        for i, batch in enumerate(collector):
            if keep is not None:
                step = batch.reshape(num_envs)
                done = step.get(("next", *_as_tuple(statistics.tensor_keys.done))).reshape(num_envs)
                for b in range(num_envs):
                    steps[b].append(step[b].select(*keep, strict=False).clone())
                    if done[b]:
                        if finished[b] < episodes_per_env:
                            kept.append((b, finished[b], torch.stack(steps[b])))
                        finished[b] += 1
                        steps[b] = []
            if min(statistics.finished(b) for b in range(num_envs)) >= episodes_per_env:
                break
            if max_batches is not None and i + 1 >= max_batches:
                break
    finally:
        collector.shutdown(close_env=False)
    order = {(r.env, r.env_episode): i for i, r in enumerate(statistics.records)}
    rollouts = [td for _, _, td in sorted(kept, key=lambda k: order.get((k[0], k[1]), len(order)))]
    return EpisodeRun(list(statistics.records), rollouts)


def _as_tuple(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)
