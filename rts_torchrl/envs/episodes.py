"""Episode statistics and frame capture as TorchRL env transforms.

Every command that runs episodes (``rts evaluate``, ``rts deploy``, in-training evaluation,
critic recordings, scripted demonstrators, the toy job) runs them through one loop,
:func:`~rts_torchrl.envs.run_episodes`, on a TorchRL :class:`~torchrl.collectors.Collector`;
what an episode did is observed by the transforms of this module, placed on the env like
TorchRL's :class:`~torchrl.record.VideoRecorder`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform

from rts_torchrl.keys import HAS_PRIOR_KEY, LATENCY_KEY, NOISE_KEY, T0_KEY, rename_keys

__all__ = ["EpisodeRecord", "EpisodeStatistics", "EpisodeFrames", "DecisionNoise"]


@dataclass
class EpisodeRecord:
    """What one episode did (one row of ``episodes.csv``).

    Decision diagnostics (``prior_fraction``, ``mean_t0``, ``latency_s``) are read from the
    actor's outputs when it writes them (a steered policy), and are ``0`` / ``1`` / ``0``
    otherwise; memory fields are filled from the commits of a
    :class:`~rts_torchrl.envs.SuccessMemoryWriter` on the same env.
    """

    arm: str
    episode: int  #: order of completion within the run
    env: int  #: environment of the batch
    env_episode: int  #: ordinal of the episode within its environment (the pairing index)
    success: bool
    max_stage: int
    completion: float  #: max stage / final stage (0..1)
    decisions: int
    control_steps: int
    prior_fraction: float
    mean_t0: float
    latency_s: float  #: mean decision latency
    memory_size: int  #: entries in the memory when the episode ended
    committed: bool  #: the episode wrote entries to the memory
    score: float  #: completion score P of the memory's progress calibration (-1 without)
    initial_state: list[float] = field(default_factory=list, repr=False)

    def row(self) -> dict[str, Any]:
        """The CSV row (everything but the initial state; booleans as 0/1)."""
        row = dict(self.__dict__)
        row.pop("initial_state")
        row["success"] = int(self.success)
        row["committed"] = int(self.committed)
        return row

    @classmethod
    def from_row(cls, row: dict[str, str]) -> EpisodeRecord:
        """The record of a CSV row written from :meth:`row` (extra columns are ignored).

        Examples:
            >>> rec = EpisodeRecord("rts", 0, 0, 0, True, 4, 1.0, 3, 30, 0.5, 0.7, 0.02, 9,
            ...                     True, 1.0)
            >>> EpisodeRecord.from_row({k: str(v) for k, v in rec.row().items()}) == rec
            True
        """
        cast = {"int": int, "float": float, "str": str, "bool": lambda v: bool(int(v))}
        return cls(**{f.name: cast[f.type](row[f.name]) for f in fields(cls)
                      if f.name != "initial_state"})


class _Running:
    __slots__ = ("stages", "priors", "t0s", "latency", "steps", "initial", "success")

    def __init__(self, initial: list[float], stage: int) -> None:
        self.stages, self.priors, self.t0s = [stage], [], []
        self.latency, self.steps, self.initial, self.success = 0.0, 0, initial, False


def _flat(td: TensorDictBase) -> TensorDictBase:
    if td.batch_dims == 0:
        return td.unsqueeze(0)
    return td.reshape(-1) if td.batch_dims > 1 else td


def _reset_envs(transform: Transform, tensordict: TensorDictBase | None, n: int) -> list[int]:
    """Environments of the batch that a (partial) reset restarts."""
    mask = None if tensordict is None else tensordict.get(transform.tensor_keys.reset, None)
    if mask is None:
        return list(range(n))
    return mask.reshape(-1).nonzero().reshape(-1).tolist()


class _EpisodeTransform(Transform):
    """Base of the episode transforms (statistics, frames, the steering guard): keys in an
    ``_AcceptedKeys`` dataclass with ``set_keys``; done / reset keys come from the parent env
    unless renamed, as TorchRL's ``InitTracker`` does."""

    def __init__(self) -> None:
        super().__init__(in_keys=[], out_keys=[])
        self._tensor_keys = self._AcceptedKeys()
        self._renamed: set[str] = set()

    @property
    def tensor_keys(self):
        return self._tensor_keys

    def set_keys(self, **kwargs):
        """Renames the keys the transform reads, e.g. ``set_keys(stage="progress")``.

        Raises:
            ValueError: for a name that is not one of its keys.
        """
        rename_keys(self, kwargs)
        self._renamed.update(kwargs)
        return self

    def set_container(self, container) -> None:
        super().set_container(container)
        parent = self.parent
        if parent is None:
            return
        # as TorchRL's InitTracker: the episode ends where the parent env says it does
        if "done" not in self._renamed and parent.done_keys:
            self._tensor_keys.done = parent.done_keys[0]
        if "reset" not in self._renamed and parent.reset_keys:
            self._tensor_keys.reset = parent.reset_keys[0]


class EpisodeStatistics(_EpisodeTransform):
    """Per-episode statistics of every environment of a batch, recorded as episodes end.

    At reset the transform notes the initial object state and stage; at every step it adds
    the control actions executed, the stage reached and, when the actor wrote them, the
    decision's ``has_prior``, ``t0`` and latency; when an environment reports ``done`` it
    appends an :class:`EpisodeRecord` to :attr:`records`. Only the first
    ``episodes_per_env`` episodes of each environment are recorded (later ones, run while
    the rest of the batch finishes, are counted but not recorded).

    Place it last on the env, after a :class:`~rts_torchrl.envs.SuccessMemoryWriter`, and
    route the writer's commits to :meth:`note_commit` so records carry the memory fields.

    Keyword Args:
        num_stages (int): the stage that completes the task (the task registry's
            ``num_stages``); success is the env's ``success`` flag or reaching it.
        arm (str, optional): name written into the records. Defaults to ``""``.
        episodes_per_env (int, optional): episodes recorded per environment. Defaults to
            unlimited.
        actions_per_step (int, optional): control actions per TorchRL step when the env
            does not say (no ``executed_actions`` entry). Defaults to ``1``.
        on_episode (callable, optional): called with each recorded :class:`EpisodeRecord`.

    Examples:
        >>> from rts_torchrl.envs import AlohaBimanualEnv
        >>> from torchrl.envs import TransformedEnv
        >>> stats = EpisodeStatistics(num_stages=4, arm="random")
        >>> env = TransformedEnv(AlohaBimanualEnv("transfer_cube", cameras=(), max_steps=4), stats)
        >>> _ = env.set_seed(0)
        >>> _ = env.rollout(10)
        >>> rec = stats.records[0]
        >>> rec.control_steps, rec.decisions, rec.success, len(rec.initial_state)
        (4, 4, False, 7)
    """

    @dataclass
    class _AcceptedKeys:
        """Keys read by :class:`EpisodeStatistics`.

        Attributes:
            stage: task stage (0..num_stages). Defaults to ``"stage"``.
            success: success flag. Defaults to ``"success"``.
            env_state: initial object state. Defaults to ``("observation", "env_state")``.
            executed: control actions executed by a step. Defaults to ``"executed_actions"``.
            has_prior, t0, latency: decision diagnostics written by a steered actor.
            done: end of episode. Defaults to the parent env's done key.
            reset: partial-reset mask. Defaults to the parent env's reset key.
        """

        stage: NestedKey = "stage"
        success: NestedKey = "success"
        env_state: NestedKey = ("observation", "env_state")
        executed: NestedKey = "executed_actions"
        has_prior: NestedKey = HAS_PRIOR_KEY
        t0: NestedKey = T0_KEY
        latency: NestedKey = LATENCY_KEY
        done: NestedKey = "done"
        reset: NestedKey = "_reset"

    def __init__(
        self,
        *,
        num_stages: int,
        arm: str = "",
        episodes_per_env: int | None = None,
        actions_per_step: int = 1,
        on_episode: Callable[[EpisodeRecord], None] | None = None,
    ) -> None:
        if int(num_stages) < 1:
            raise ValueError(f"EpisodeStatistics: num_stages must be >= 1, got {num_stages!r}.")
        if episodes_per_env is not None and int(episodes_per_env) < 1:
            raise ValueError(
                f"EpisodeStatistics: episodes_per_env must be >= 1 or None, got {episodes_per_env!r}."
            )
        super().__init__()
        self.num_stages = int(num_stages)
        self.arm = arm
        self.episodes_per_env = None if episodes_per_env is None else int(episodes_per_env)
        self.actions_per_step = int(actions_per_step)
        self.on_episode = on_episode
        self.records: list[EpisodeRecord] = []
        self._running: dict[int, _Running] = {}
        self._finished: dict[int, int] = {}
        self._commits: dict[int, Any] = {}

    def finished(self, env_index: int) -> int:
        """Episodes of ``env_index`` that ended so far (recorded or not)."""
        return self._finished.get(env_index, 0)

    def note_commit(self, env_index: int, *, written: int, score: float, memory_size: int) -> None:
        """Attaches what the memory did with the episode of ``env_index`` that is ending
        (entries written, completion score P, memory size after the commit); call it from
        the :class:`~rts_torchrl.envs.SuccessMemoryWriter`'s ``on_commit``."""
        self._commits[env_index] = (int(written), float(score), int(memory_size))

    # ------------------------------------------------------------ transform API
    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        reset = _flat(tensordict_reset)
        n = reset.shape[0]
        state = reset.get(self.tensor_keys.env_state, None)
        stage = reset.get(self.tensor_keys.stage).reshape(n)
        for b in _reset_envs(self, tensordict, n):
            initial = [] if state is None else state[b].reshape(-1).tolist()
            self._running[b] = _Running(initial, int(stage[b]))
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        td, nxt = _flat(tensordict), _flat(next_tensordict)
        n = td.shape[0]
        keys = self.tensor_keys
        has_prior, t0, latency = (td.get(k, None) for k in (keys.has_prior, keys.t0, keys.latency))
        executed = nxt.get(keys.executed, None)
        stage = nxt.get(keys.stage).reshape(n)
        success = nxt.get(keys.success, None)
        done = nxt.get(keys.done).reshape(n)
        for b in range(n):
            run = self._running.get(b)
            if run is None:  # joined mid-episode
                continue
            run.priors.append(False if has_prior is None else bool(has_prior.reshape(n)[b]))
            run.t0s.append(1.0 if t0 is None else float(t0.reshape(n)[b]))
            run.latency += 0.0 if latency is None else float(latency.reshape(n)[b])
            run.steps += (self.actions_per_step if executed is None
                          else int(executed.reshape(n)[b]))
            run.stages.append(int(stage[b]))
            run.success = run.success or (success is not None and bool(success.reshape(n)[b]))
            if done[b]:
                self._end(b, run)
        return next_tensordict

    def _end(self, b: int, run: _Running) -> None:
        del self._running[b]
        count = self._finished.get(b, 0)
        self._finished[b] = count + 1
        commit = self._commits.pop(b, None)
        if self.episodes_per_env is not None and count >= self.episodes_per_env:
            return
        decisions = len(run.priors)
        best = max(run.stages)
        rec = EpisodeRecord(
            arm=self.arm, episode=len(self.records), env=b, env_episode=count,
            success=run.success or best >= self.num_stages, max_stage=best,
            completion=best / self.num_stages, decisions=decisions, control_steps=run.steps,
            prior_fraction=sum(run.priors) / decisions, mean_t0=sum(run.t0s) / decisions,
            latency_s=run.latency / decisions,
            memory_size=0 if commit is None else commit[2],
            committed=False if commit is None else commit[0] > 0,
            score=-1.0 if commit is None else commit[1],
            initial_state=run.initial,
        )
        self.records.append(rec)
        if self.on_episode is not None:
            self.on_episode(rec)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(arm={self.arm!r}, num_stages={self.num_stages})"


class EpisodeFrames(_EpisodeTransform):
    """Keeps the frames of chosen cameras, and the stage, of every finished episode.

    Frames are taken at reset and after every step (``T + 1`` per episode of ``T`` steps),
    the inputs a progress critic scores. Finished episodes land in :attr:`episodes` as
    ``{"frames": {camera: uint8 [T + 1, C, H, W]}, "stages": long [T + 1]}``.

    Args:
        cameras (sequence of str): cameras to keep, read at ``(*image_key, camera)``.

    Keyword Args:
        image_key (NestedKey, optional): the image sub-tensordict. Defaults to
            ``("observation", "image")``.

    Examples:
        >>> from rts_torchrl.envs import AlohaBimanualEnv
        >>> from torchrl.envs import TransformedEnv
        >>> frames = EpisodeFrames(["top"])
        >>> env = TransformedEnv(AlohaBimanualEnv("transfer_cube", image_size=(24, 32),
        ...                                       max_steps=3), frames)
        >>> _ = env.rollout(5)
        >>> ep = frames.episodes[0]
        >>> ep["frames"]["top"].shape, ep["stages"].shape
        (torch.Size([4, 3, 24, 32]), torch.Size([4]))
    """

    @dataclass
    class _AcceptedKeys:
        """Keys read by :class:`EpisodeFrames` (stage, done and reset as for
        :class:`EpisodeStatistics`)."""

        stage: NestedKey = "stage"
        done: NestedKey = "done"
        reset: NestedKey = "_reset"

    def __init__(self, cameras: Sequence[str], *,
                 image_key: NestedKey = ("observation", "image")) -> None:
        if not cameras:
            raise ValueError("EpisodeFrames: name at least one camera to keep.")
        super().__init__()
        self.cameras = tuple(cameras)
        self.image_key = (image_key,) if isinstance(image_key, str) else tuple(image_key)
        self.episodes: list[dict[str, Any]] = []
        self._running: dict[int, dict[str, list]] = {}

    def _grab(self, td: TensorDictBase, b: int, run: dict[str, list]) -> None:
        for c in self.cameras:
            run[c].append(td.get((*self.image_key, c))[b].clone())
        run["stages"].append(int(td.get(self.tensor_keys.stage).reshape(td.shape[0])[b]))

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        reset = _flat(tensordict_reset)
        for b in _reset_envs(self, tensordict, reset.shape[0]):
            self._running[b] = {c: [] for c in (*self.cameras, "stages")}
            self._grab(reset, b, self._running[b])
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        nxt = _flat(next_tensordict)
        done = nxt.get(self.tensor_keys.done).reshape(nxt.shape[0])
        for b in range(nxt.shape[0]):
            run = self._running.get(b)
            if run is None:
                continue
            self._grab(nxt, b, run)
            if done[b]:
                self.episodes.append({
                    "frames": {c: torch.stack(run[c]) for c in self.cameras},
                    "stages": torch.tensor(run["stages"], dtype=torch.int64),
                })
                del self._running[b]
        return next_tensordict


def episode_noise_seed(seed: int, env: int, episode: int) -> int:
    """A 63-bit generator seed for ``(seed, env, episode)``, mixed by NumPy's ``SeedSequence``.

    Examples:
        >>> episode_noise_seed(0, 0, 0) == episode_noise_seed(0, 0, 0) != episode_noise_seed(0, 0, 1)
        True
    """
    import numpy as np

    state = np.random.SeedSequence([int(seed), int(env), int(episode)]).generate_state(2, np.uint32)
    return int((int(state[0]) << 31) ^ int(state[1]))


class DecisionNoise(_EpisodeTransform):
    r"""Writes the sampler's initial noise for the next decision, drawn per episode.

    Every environment of the batch draws from its own generator, re-seeded at each reset
    from ``(seed, env, episode)`` (:func:`episode_noise_seed`), so the noise of decision
    :math:`d` of episode :math:`e` does not depend on how long earlier episodes ran. Two arms
    of a paired comparison (base and RtS, same ``seed``) then share their random numbers
    decision by decision: an episode RtS does not steer is the base arm's episode, and the
    paired difference measures only what steering changed. Without it the noise is one
    stream, and a single episode that ends earlier in one arm shifts every later one.

    The entry is ``[*B, H, A]`` at ``noise`` (the policy's ``("rts", "noise")``), written at
    reset and after every step; :class:`~rts_torchrl.modules.RetrieveThenSteerPolicy` reads
    it instead of drawing its own. The stochastic DDPM sampler's per-step noise is a function
    of this noise (:func:`~rts_torchrl.modules.samplers.chain_noise`), so it is paired too;
    random numbers an adapter draws itself (the LeRobot adapters' padding noise for
    ``max_action_dim > action_dim``) still come from their own streams, so with those an
    unsteered RtS decision is not exactly the base arm's.

    Args:
        shape (tuple of int): ``(H, A)``, the policy's normalised chunk shape.

    Keyword Args:
        seed (int): the deployment seed.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl.envs.custom import ToyVLAEnv
        >>> env = TransformedEnv(ToyVLAEnv(), DecisionNoise((2, 3), seed=0))
        >>> td = env.reset()
        >>> first = td["rts", "noise"].clone()
        >>> td = env.reset()  # the next episode: other numbers
        >>> td["rts", "noise"].shape, bool((td["rts", "noise"] != first).any())
        (torch.Size([2, 3]), True)
    """

    @dataclass
    class _AcceptedKeys:
        """Keys of :class:`DecisionNoise`: ``noise`` (written), done and reset (read)."""

        noise: NestedKey = NOISE_KEY
        done: NestedKey = "done"
        reset: NestedKey = "_reset"

    def __init__(self, shape: Sequence[int], *, seed: int) -> None:
        shape = tuple(int(n) for n in shape)
        if len(shape) != 2 or min(shape) < 1:
            raise ValueError(f"DecisionNoise: shape must be (H, A) with H, A >= 1, got {shape}.")
        super().__init__()
        self.shape = shape
        self.seed = int(seed)
        self._generators: dict[int, torch.Generator] = {}
        self._episodes: dict[int, int] = {}
        self._current: dict[int, torch.Tensor] = {}

    def _restart(self, b: int) -> None:
        episode = self._episodes.get(b, 0)
        self._episodes[b] = episode + 1
        self._generators[b] = torch.Generator().manual_seed(episode_noise_seed(self.seed, b, episode))

    def _next(self, b: int) -> torch.Tensor:
        if b not in self._generators:  # stepped before its first reset: episode 0
            self._restart(b)
        self._current[b] = torch.randn(self.shape, generator=self._generators[b])
        return self._current[b]

    def _write(self, td: TensorDictBase, noise: list[torch.Tensor]) -> TensorDictBase:
        td.set(self.tensor_keys.noise, torch.stack(noise).reshape(*td.shape, *self.shape))
        return td

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        n = _flat(tensordict_reset).shape[0]
        restarted = set(_reset_envs(self, tensordict, n))
        for b in restarted:
            self._restart(b)
        # an env the (partial) reset does not restart keeps its pending noise: no draw
        noise = [self._next(b) if b in restarted or b not in self._current else self._current[b]
                 for b in range(n)]
        return self._write(tensordict_reset, noise)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._write(next_tensordict, [self._next(b) for b in range(_flat(next_tensordict).shape[0])])

    def transform_observation_spec(self, observation_spec):
        from torchrl.data import Unbounded

        observation_spec[self.tensor_keys.noise] = Unbounded(
            shape=(*observation_spec.shape, *self.shape), dtype=torch.float32,
            device=observation_spec.device)
        return observation_spec
