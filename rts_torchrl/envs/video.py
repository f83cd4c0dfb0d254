"""Videos of episodes as H.264 MP4: a writer and a reader on imageio-ffmpeg, and the
:class:`EpisodeVideo` transform that records the episodes asked for.

TorchRL's :class:`~torchrl.record.VideoRecorder` writes MP4 through torchcodec, which does
not pair with our torch pin; this module encodes with the ffmpeg binary that imageio-ffmpeg
ships (``libx264``, ``yuv420p``, ``+faststart``), so the files play in any browser or player.
:class:`EpisodeVideo` sits on the env beside the other episode transforms and reads the
control-rate frames of :class:`~rts_torchrl.envs.AlohaBimanualEnv` (``video_camera=``), or
any per-step image entry.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from rts_torchrl.envs.episodes import _EpisodeTransform, _flat, _reset_envs
from rts_torchrl.keys import HAS_PRIOR_KEY, STEER_KEY, T0_KEY

__all__ = ["Mp4Writer", "write_mp4", "read_mp4", "VideoRecord", "EpisodeVideo",
           "resolve_episodes"]


def _ffmpeg():
    try:
        import imageio_ffmpeg
    except ImportError as err:  # pragma: no cover - exercised only without the dependency
        raise ImportError(
            "MP4 videos are encoded with imageio-ffmpeg (a dependency of rts_torchrl): "
            "pip install -c constraints.txt imageio-ffmpeg"
        ) from err
    return imageio_ffmpeg


def _hwc(frame) -> np.ndarray:
    """A frame as a contiguous uint8 ``[H, W, 3]`` array (from ``[3, H, W]`` or ``[H, W, 3]``)."""
    arr = frame.detach().cpu().numpy() if isinstance(frame, torch.Tensor) else np.asarray(frame)
    if arr.ndim != 3 or 3 not in (arr.shape[0], arr.shape[-1]):
        raise ValueError(f"Mp4Writer: a frame must be [3, H, W] or [H, W, 3], got shape "
                         f"{tuple(arr.shape)}.")
    if arr.shape[-1] != 3:
        arr = arr.transpose(1, 2, 0)
    if arr.dtype != np.uint8:
        raise ValueError(f"Mp4Writer: frames must be uint8, got {arr.dtype}; convert with "
                         "(x * 255).clamp(0, 255).to(torch.uint8).")
    return np.ascontiguousarray(arr)


class Mp4Writer:
    """Streams RGB frames into an H.264 MP4 file (``libx264``, ``yuv420p``).

    The file appears at ``path`` only when :meth:`close` succeeds (frames go to a ``.part``
    file first), so a crash never leaves a truncated video under the final name. ``yuv420p``
    needs even sizes: an odd height or width is padded by repeating the last row or column.

    Args:
        path (str or Path): the ``.mp4`` file to write.

    Keyword Args:
        fps (float): frames per second (the control rate for robot videos).
        quality (float, optional): imageio-ffmpeg quality, 1 (worst) to 10; ``6`` is x264
            CRF 20. Defaults to ``6``.

    Examples:
        >>> import tempfile, torch
        >>> path = tempfile.mkdtemp() + "/ramp.mp4"
        >>> with Mp4Writer(path, fps=50) as w:
        ...     for i in range(10):
        ...         w.write(torch.full((3, 24, 32), 20 * i, dtype=torch.uint8))
        >>> frames, fps = read_mp4(path)
        >>> frames.shape, fps
        (torch.Size([10, 3, 24, 32]), 50.0)
    """

    def __init__(self, path: str | os.PathLike, *, fps: float, quality: float = 6) -> None:
        if not float(fps) > 0:
            raise ValueError(f"Mp4Writer: fps must be > 0, got {fps!r}.")
        self.path = Path(path)
        self.fps = float(fps)
        self.quality = quality
        self.frames = 0
        self.size: tuple[int, int] | None = None  # (H, W) of the frames given
        self._gen = None
        self._part = self.path.with_name(self.path.name + ".part")

    def write(self, frame) -> None:
        """Appends one uint8 frame, ``[3, H, W]`` or ``[H, W, 3]``; every frame has the size
        of the first."""
        arr = _hwc(frame)
        if self.size is None:
            self.size = arr.shape[:2]
            h, w = self.size
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._gen = _ffmpeg().write_frames(
                str(self._part), (w + w % 2, h + h % 2), fps=self.fps, codec="libx264",
                pix_fmt_out="yuv420p", quality=self.quality, macro_block_size=1,
                ffmpeg_log_level="error", output_params=["-movflags", "+faststart", "-f", "mp4"])
            self._gen.send(None)
        elif arr.shape[:2] != self.size:
            raise ValueError(f"Mp4Writer: frame {self.frames} of {self.path.name} is "
                             f"{arr.shape[:2]}, the first was {self.size}; all frames of a "
                             "video have one size.")
        if arr.shape[0] % 2:
            arr = np.concatenate([arr, arr[-1:]], axis=0)
        if arr.shape[1] % 2:
            arr = np.concatenate([arr, arr[:, -1:]], axis=1)
        self._gen.send(np.ascontiguousarray(arr))
        self.frames += 1

    def close(self) -> Path:
        """Finishes the file and moves it to :attr:`path`; returns the path.

        Raises:
            ValueError: no frame was written.
        """
        if self._gen is None:
            raise ValueError(f"Mp4Writer: no frame was written to {self.path}; write at least one.")
        self._gen.close()
        self._gen = None
        os.replace(self._part, self.path)
        return self.path

    def abort(self) -> None:
        """Stops writing and removes the partial file."""
        if self._gen is not None:
            try:
                self._gen.close()
            finally:
                self._gen = None
        self._part.unlink(missing_ok=True)

    def __enter__(self) -> Mp4Writer:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def write_mp4(path: str | os.PathLike, frames: Iterable, *, fps: float, quality: float = 6) -> Path:
    """Writes uint8 frames (``[T, 3, H, W]``, or an iterable of ``[3, H, W]`` / ``[H, W, 3]``)
    as an H.264 MP4; returns the path (see :class:`Mp4Writer`)."""
    with Mp4Writer(path, fps=fps, quality=quality) as writer:
        for frame in frames:
            writer.write(frame)
    return Path(path)


def read_mp4(path: str | os.PathLike) -> tuple[torch.Tensor, float]:
    """Decodes a video with imageio-ffmpeg; returns uint8 frames ``[T, 3, H, W]`` and the fps.

    Raises:
        FileNotFoundError: no file at ``path``.
    """
    if not Path(path).is_file():
        raise FileNotFoundError(f"read_mp4: no video at {path}.")
    reader = _ffmpeg().read_frames(str(path))
    meta = next(reader)
    w, h = meta["size"]
    frames = [np.frombuffer(buf, dtype=np.uint8).reshape(h, w, 3) for buf in reader]
    if not frames:
        return torch.zeros(0, 3, h, w, dtype=torch.uint8), float(meta["fps"])
    out = torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2).contiguous()
    return out, float(meta["fps"])


def resolve_episodes(episodes: Sequence[int], episodes_per_env: int, owner: str = "episodes") -> list[int]:
    """Episode indices with negatives counted from the end (``-1`` = the last of
    ``episodes_per_env``), sorted, without repeats.

    Raises:
        ValueError: an index outside ``[-episodes_per_env, episodes_per_env - 1]``.

    Examples:
        >>> resolve_episodes([0, 10, -1], 60)
        [0, 10, 59]
        >>> resolve_episodes([3], 2, "video.episodes")
        Traceback (most recent call last):
        ...
        ValueError: video.episodes: episode 3 is out of range for 2 episodes per environment; pass indices in [-2, 1].
    """
    n = int(episodes_per_env)
    out = set()
    for k in episodes:
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not -n <= int(k) < n:
            raise ValueError(f"{owner}: episode {k!r} is out of range for {n} episodes per "
                             f"environment; pass indices in [{-n}, {n - 1}].")
        out.add(int(k) % n)
    return sorted(out)


@dataclass
class VideoRecord:
    """One recorded episode: the MP4 and what each of its frames shows.

    ``decisions`` holds one entry per decision, ``{"frame": first frame it covers, "t0",
    "steered"}`` (``steered``: the decision had a prior; ``t0 = 1`` is the base sampler);
    frame 0 is the initial state, frame ``i`` the state after control action ``i``.
    """

    path: Path
    env: int
    episode: int  #: ordinal of the episode within its environment (the pairing index)
    frames: int
    height: int
    width: int
    fps: float
    success: bool
    control_steps: int
    guard_steered: bool | None  #: the steering guard's choice for the episode, if it ran
    decisions: list[dict[str, Any]] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        """The sidecar JSON (``path`` as its file name)."""
        data = dict(self.__dict__)
        data["path"] = self.path.name
        return data


class _Recording:
    __slots__ = ("writer", "decisions", "success", "steps", "guard")

    def __init__(self, writer: Mp4Writer) -> None:
        self.writer, self.decisions, self.success, self.steps, self.guard = writer, [], False, 0, None


class EpisodeVideo(_EpisodeTransform):
    """Writes the chosen episodes of every environment of a batch as H.264 MP4 files.

    Frames are read from ``frames`` after every reset and step: a ``[n, 3, H, W]`` entry (the
    control-rate frames of :class:`~rts_torchrl.envs.AlohaBimanualEnv` with
    ``video_camera=``; after a step the first ``executed`` of them are new, after a reset the
    first is the initial state) or a ``[3, H, W]`` image (one frame per step). The file of
    episode ``k`` of environment ``b`` is ``{directory}/{prefix}_env{b}_ep{k:04d}.mp4``,
    with a JSON sidecar of the same name holding :class:`VideoRecord` (per-decision ``t0`` and
    whether it was steered, read from the actor's outputs like
    :class:`~rts_torchrl.envs.EpisodeStatistics` does). Streams frames to disk: nothing is
    kept in memory.

    Args:
        directory (str or Path): where the videos go.

    Keyword Args:
        episodes (sequence of int, optional): episode ordinals of each environment to record
            (negative: from the end, with ``episodes_per_env``). Defaults to every episode.
        episodes_per_env (int, optional): episodes each environment runs, to resolve
            negative indices. Defaults to ``None``.
        fps (float, optional): frame rate; the control rate for control-rate frames.
            Defaults to ``50`` (ALOHA's control rate).
        prefix (str, optional): file name prefix (e.g. the arm). Defaults to ``"episode"``.
        on_video (callable, optional): called with each written :class:`VideoRecord`.

    Examples:
        >>> import tempfile
        >>> from torchrl.envs import TransformedEnv
        >>> from rts_torchrl.envs import AlohaBimanualEnv
        >>> out = tempfile.mkdtemp()
        >>> env = TransformedEnv(
        ...     AlohaBimanualEnv("transfer_cube", cameras=(), max_steps=6, actions_per_step=3,
        ...                      video_camera="angle", video_size=(24, 32), video_episodes=[1]),
        ...     EpisodeVideo(out, episodes=[1], fps=50))
        >>> _ = env.set_seed(0)
        >>> _ = env.rollout(6, break_when_any_done=False)   # two episodes of 2 steps
        >>> [(v.episode, v.frames, v.control_steps) for v in env.transform.videos]
        [(1, 7, 6)]
        >>> read_mp4(env.transform.videos[0].path)[0].shape
        torch.Size([7, 3, 24, 32])
    """

    @dataclass
    class _AcceptedKeys:
        """Keys read by :class:`EpisodeVideo`.

        Attributes:
            frames: the frames. Defaults to ``"video_frames"``.
            executed: control actions executed by a step. Defaults to ``"executed_actions"``.
            has_prior, t0: decision diagnostics written by a steered actor.
            steer: the steering guard's flag (:class:`~rts_torchrl.envs.SteeringGuard`).
            success: success flag. Defaults to ``"success"``.
            done, reset: the parent env's done / reset keys.
        """

        frames: NestedKey = "video_frames"
        executed: NestedKey = "executed_actions"
        has_prior: NestedKey = HAS_PRIOR_KEY
        t0: NestedKey = T0_KEY
        steer: NestedKey = STEER_KEY
        success: NestedKey = "success"
        done: NestedKey = "done"
        reset: NestedKey = "_reset"

    def __init__(self, directory: str | os.PathLike, *, episodes: Sequence[int] | None = None,
                 episodes_per_env: int | None = None, fps: float = 50.0, prefix: str = "episode",
                 on_video: Callable[[VideoRecord], None] | None = None) -> None:
        if not float(fps) > 0:
            raise ValueError(f"EpisodeVideo: fps must be > 0, got {fps!r}.")
        if not prefix or any(c in prefix for c in "/\\\0"):
            raise ValueError(f"EpisodeVideo: prefix must be a plain file-name part, got {prefix!r}.")
        if episodes is not None:
            if any(int(k) < 0 for k in episodes) and episodes_per_env is None:
                raise ValueError(f"EpisodeVideo: negative episodes {list(episodes)} count from "
                                 "the end; pass episodes_per_env to resolve them.")
            if episodes_per_env is not None:
                episodes = resolve_episodes(episodes, episodes_per_env, "EpisodeVideo")
        super().__init__()
        self.directory = Path(directory)
        self.episodes = None if episodes is None else frozenset(int(k) for k in episodes)
        self.fps = float(fps)
        self.prefix = prefix
        self.on_video = on_video
        self.videos: list[VideoRecord] = []
        self._running: dict[int, _Recording] = {}
        self._started: dict[int, int] = {}  # episodes started per env

    def path_of(self, env: int, episode: int) -> Path:
        """Where the video of ``episode`` of environment ``env`` goes."""
        return self.directory / f"{self.prefix}_env{env}_ep{episode:04d}.mp4"

    def _frames(self, td: TensorDictBase, b: int, count: int | None) -> list[torch.Tensor]:
        x = td.get(self.tensor_keys.frames, None)
        if x is None:
            raise KeyError(f"EpisodeVideo: the env writes no {self.tensor_keys.frames!r} entry; build "
                           "AlohaBimanualEnv with video_camera=... (and the same video_episodes), "
                           "or set_keys(frames=<an image key>).")
        x = x[b]
        if x.ndim == 3:
            return [x]
        if x.ndim != 4:
            raise ValueError(f"EpisodeVideo: {self.tensor_keys.frames!r} must be [3, H, W] or "
                             f"[n, 3, H, W] per environment, got {tuple(x.shape)}.")
        return list(x[: x.shape[0] if count is None else count])

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        reset = _flat(tensordict_reset)
        for b in _reset_envs(self, tensordict, reset.shape[0]):
            old = self._running.pop(b, None)
            if old is not None:  # reset before done: the episode never finished
                old.writer.abort()
            k = self._started.get(b, 0)
            self._started[b] = k + 1
            if self.episodes is not None and k not in self.episodes:
                continue
            run = _Recording(Mp4Writer(self.path_of(b, k), fps=self.fps))
            run.writer.write(self._frames(reset, b, 1)[0])
            self._running[b] = run
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        if not self._running:
            return next_tensordict
        td, nxt = _flat(tensordict), _flat(next_tensordict)
        n = nxt.shape[0]
        keys = self.tensor_keys
        has_prior, t0, steer = (td.get(k, None) for k in (keys.has_prior, keys.t0, keys.steer))
        executed = nxt.get(keys.executed, None)
        success = nxt.get(keys.success, None)
        done = nxt.get(keys.done).reshape(n)
        for b, run in list(self._running.items()):
            count = None if executed is None else int(executed.reshape(n)[b])
            if run.guard is None and steer is not None:
                run.guard = bool(steer.reshape(n)[b])
            run.decisions.append({
                "frame": run.writer.frames - 1,  # the frame the decision saw
                "t0": 1.0 if t0 is None else float(t0.reshape(n)[b]),
                "steered": False if has_prior is None else bool(has_prior.reshape(n)[b]),
            })
            frames = self._frames(nxt, b, count)
            for frame in frames:
                run.writer.write(frame)
            run.steps += len(frames) if count is None else count
            run.success = run.success or (success is not None and bool(success.reshape(n)[b]))
            if done[b]:
                self._finish(b, run)
        return next_tensordict

    def _finish(self, b: int, run: _Recording) -> None:
        from rts_torchrl._io import atomic_write_json

        del self._running[b]
        path = run.writer.close()
        h, w = run.writer.size
        rec = VideoRecord(path=path, env=b, episode=self._started[b] - 1, frames=run.writer.frames,
                          height=int(h), width=int(w), fps=self.fps, success=run.success,
                          control_steps=run.steps, guard_steered=run.guard,
                          decisions=run.decisions)
        atomic_write_json(path.with_suffix(".json"), rec.to_json())
        self.videos.append(rec)
        if self.on_video is not None:
            self.on_video(rec)

    def close(self) -> None:
        """Drops the episodes still running (their partial files are removed)."""
        for run in self._running.values():
            run.writer.abort()
        self._running.clear()

    def __repr__(self) -> str:
        eps = "all" if self.episodes is None else sorted(self.episodes)
        return f"{type(self).__name__}(directory={str(self.directory)!r}, episodes={eps}, fps={self.fps})"
