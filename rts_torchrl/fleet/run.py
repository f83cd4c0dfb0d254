"""``rts fleet``: N robots deploy at once on Ray, with one hosted success memory."""

from __future__ import annotations

import csv
import json
import logging
import os
import time
from collections.abc import Callable
from dataclasses import fields, replace
from pathlib import Path
from typing import Any

from rts_torchrl.envs.episodes import EpisodeRecord
from rts_torchrl.fleet.config import ROBOT_SEED_STRIDE, FleetConfig

__all__ = ["run_fleet", "start_host", "import_ray", "robot_seed", "FleetRobot",
           "read_robot_rows", "read_acks", "plot_fleet_success"]

log = logging.getLogger("rts_torchrl.fleet")


def import_ray():
    """``ray``, or an ImportError saying how to install it."""
    try:
        import ray
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError(
            "rts fleet runs on Ray, which is not installed: pip install -c constraints.txt "
            "-e '.[fleet]' (or pip install ray).") from err
    return ray


def robot_seed(seed: int, robot: int, attempt: int = 0) -> int:
    """The deployment seed of ``robot``'s ``attempt``-th run (``0``: its first; a restarted
    robot continues with a fresh seed stream, so that it does not replay its first episodes).

    Examples:
        >>> robot_seed(10_000, 0), robot_seed(10_000, 3), robot_seed(10_000, 3, attempt=1)
        (10000, 13000, 13100)
    """
    return int(seed) + ROBOT_SEED_STRIDE * int(robot) + 100 * int(attempt)


def start_host(directory, key_dim: int, horizon: int, action_dim: int, **kwargs):
    """Starts a :class:`~rts_torchrl.fleet.SuccessMemoryHost` as a Ray actor and waits until
    it serves: a threaded actor (commits and long polls run concurrently) that Ray restarts
    whenever its process dies (it reopens ``directory``, every acknowledged commit in it)."""
    ray = import_ray()
    from rts_torchrl.fleet.host import SuccessMemoryHost

    actor = ray.remote(num_cpus=0, max_restarts=-1, max_concurrency=64)(SuccessMemoryHost)
    handle = actor.remote(str(directory), key_dim, horizon, action_dim, **kwargs)
    ray.get(handle.pid.remote())
    return handle


class FleetRobot:
    """One robot of a fleet (run as a Ray actor by :func:`run_fleet`): the RtS arm of
    ``rts deploy`` (:func:`~rts_torchrl.deploy.deployment.run_arm`, its TorchRL collector
    and env transforms) with a :class:`~rts_torchrl.fleet.FleetMemoryReplica` as its memory
    and a :class:`~rts_torchrl.fleet.FleetMemorySync` on its env.

    Its episodes are appended to ``{out_dir}/robot-<r>/episodes.csv`` as they end and its
    acknowledged commits to ``acks.jsonl`` beside it, so what a killed robot finished is
    on disk.
    """

    def __init__(self, config: dict[str, Any], robot: int, host) -> None:
        self.config, self.robot, self.host = config, int(robot), host
        self._running = False

    def pid(self) -> int:
        return os.getpid()

    def busy(self) -> bool:
        """Whether a :meth:`run` is in progress in this process."""
        return self._running

    def run(self, episodes: int, seed: int, run_id: str) -> dict[str, Any]:
        if self._running:
            raise RuntimeError(f"{robot_name(self.robot)} is already running its episodes")
        self._running = True
        try:
            return self._run(episodes, seed, run_id)
        finally:
            self._running = False

    def _run(self, episodes: int, seed: int, run_id: str) -> dict[str, Any]:
        import torch

        from rts_torchrl.deploy.build import memory_settings
        from rts_torchrl.deploy.deployment import config_json, open_episodes_csv, run_arm
        from rts_torchrl.fleet.replica import FleetMemoryReplica, FleetMemorySync
        from rts_torchrl.policies import load_policy

        torch.set_num_threads(1)
        cfg = FleetConfig.from_dict({**self.config, "episodes": int(episodes), "seed": int(seed),
                                     "progress": False, "logger": ""})
        out = robot_dir(cfg.out_dir, self.robot)
        out.mkdir(parents=True, exist_ok=True)
        frozen = load_policy(cfg.checkpoint)
        dims, settings = memory_settings(cfg, frozen, cfg.env.num_envs)
        partition = robot_name(self.robot) if cfg.scope == "robot" else "fleet"
        replica = FleetMemoryReplica(self.host, *dims, partition=partition,
                                     source=robot_name(self.robot), acks=out / "acks.jsonl",
                                     commit_timeout_s=cfg.commit_timeout_s, **settings)
        columns = robot_columns()
        fh, writer = open_episodes_csv(out / "episodes.csv", columns[1:])
        start = time.perf_counter()
        try:
            with fh:
                def write_row(rec: EpisodeRecord) -> None:
                    writer.writerow({"run_id": run_id, "robot": self.robot, "seed": seed,
                                     **rec.row()})
                    fh.flush()

                records, info = run_arm(cfg, frozen, "rts", memory=replica, csv_writer=write_row,
                                        transforms=[FleetMemorySync(replica)])
        finally:
            replica.close(timeout=max(30.0, cfg.commit_timeout_s))
        info = json.loads(json.dumps(info, default=str))
        info["fleet"] = replica.fleet_stats()
        info["wall_s"] = time.perf_counter() - start
        info["config"] = config_json(cfg)
        return {"robot": self.robot, "run_id": run_id, "episodes": len(records), "info": info}


def robot_name(robot: int) -> str:
    return f"robot-{int(robot)}"


def robot_dir(out_dir, robot: int) -> Path:
    return Path(out_dir) / robot_name(robot)


def robot_columns() -> list[str]:
    """The columns of a robot's ``episodes.csv``."""
    return ["run_id", "robot", "seed",
            *(f.name for f in fields(EpisodeRecord) if f.name != "initial_state")]


def read_robot_rows(out_dir, robot: int, run_ids=None) -> list[dict[str, Any]]:
    """The rows of ``robot``'s ``episodes.csv`` (of ``run_ids`` when given), in file order."""
    path = robot_dir(out_dir, robot) / "episodes.csv"
    if not path.exists():
        return []
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    return [r for r in rows if run_ids is None or r["run_id"] in run_ids]


def read_acks(out_dir, robot: int) -> list[dict[str, Any]]:
    """The acknowledged commits ``robot`` logged (lines cut by a kill are skipped)."""
    from rts_torchrl.fleet.replica import read_acks_file

    return read_acks_file(robot_dir(out_dir, robot) / "acks.jsonl")


def plot_fleet_success(curves: dict[str, list[bool]], path, title: str = "") -> None:
    """Cumulative success vs episodes per robot: one line per robot, and the fleet's (the
    success rate of every robot's first ``j`` episodes)."""
    from rts_torchrl.deploy.plots import _pyplot

    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 3.4), dpi=110)
    for name, wins in curves.items():
        cum = [sum(wins[: j + 1]) / (j + 1) for j in range(len(wins))]
        ax.plot(range(1, len(wins) + 1), cum, lw=1, alpha=0.7, label=name)
    longest = max((len(w) for w in curves.values()), default=0)
    fleet = []
    for j in range(1, longest + 1):
        seen = [w[:j] for w in curves.values()]
        total = sum(len(s) for s in seen)
        fleet.append(sum(sum(s) for s in seen) / total)
    if fleet:
        ax.plot(range(1, longest + 1), fleet, lw=2.5, color="black", label="fleet")
    ax.set_xlabel("episodes per robot")
    ax.set_ylabel("cumulative success rate")
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _init_ray(cfg: FleetConfig):
    ray = import_ray()
    if ray.is_initialized():
        return ray, False
    kwargs = dict(include_dashboard=False, log_to_driver=False,
                  runtime_env={"env_vars": {"OMP_NUM_THREADS": "1",
                                            "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}})
    if cfg.address is not None:
        ray.init(address=cfg.address, **kwargs)
    else:
        ray.init(num_cpus=cfg.cpus, **kwargs)
    return ray, True


def run_fleet(cfg: FleetConfig, *, on_start: Callable[[Any, list[Any]], None] | None = None
              ) -> dict[str, Any]:
    """Runs the fleet ``cfg`` describes and writes its outputs in ``cfg.out_dir``.

    Starts (or joins, ``cfg.address``) Ray, hosts the memory (:func:`start_host`, persisted in
    ``cfg.memory.dir`` or ``{out_dir}/memory``), runs ``cfg.robots``
    :class:`FleetRobot` actors at once, and restarts a robot whose process died up to
    ``cfg.restarts`` times (its remaining episodes, a fresh seed; its unfinished episode is
    lost). Writes ``robot-<r>/`` (``episodes.csv``, ``acks.jsonl``, ``results.json``),
    ``episodes.csv`` (every robot's rows), ``results.json`` (per robot and fleet-wide:
    success with CIs, the commit-to-visible delays, restarts, the host's memory) and
    ``cumulative_success.png`` (one curve per robot and the fleet's).

    ``on_start(host, robots)`` is called with the actor handles once they serve (the fault
    tests use it to kill them).
    """
    from rts_torchrl.deploy.build import memory_settings
    from rts_torchrl.deploy.config import resolve_checkpoint
    from rts_torchrl.deploy.deployment import config_json, new_run_id, remove_stale_results
    from rts_torchrl.policies import load_policy

    out = Path(cfg.out_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    checkpoint = str(resolve_checkpoint(cfg.checkpoint).resolve())
    memory_dir = Path(cfg.memory.dir).resolve() if cfg.memory.dir else out / "memory"
    remove_stale_results(out)
    fleet_id = new_run_id()
    frozen = load_policy(checkpoint)
    dims, settings = memory_settings(cfg, frozen, 1)
    index = settings["index"]
    robot_cfg = config_json(replace(cfg, checkpoint=checkpoint, out_dir=str(out)))
    robot_cfg["memory"]["dir"] = None
    ray, started = _init_ray(cfg)
    host = None
    try:
        host = start_host(memory_dir, *dims, capacity=cfg.memory.capacity,
                          index_min_size=None if index is None else index.min_size,
                          index_nprobe=cfg.memory.index_nprobe)
        actor = ray.remote(num_cpus=0, max_restarts=cfg.restarts, max_concurrency=2)(FleetRobot)
        robots = [actor.remote(robot_cfg, r, host) for r in range(cfg.robots)]
        pids = ray.get([r.pid.remote() for r in robots])
        if on_start is not None:
            on_start(host, robots)
        attempts = {r: 0 for r in range(cfg.robots)}
        run_ids = {r: [] for r in range(cfg.robots)}
        results: dict[int, list[dict[str, Any]]] = {r: [] for r in range(cfg.robots)}
        lost: dict[int, str] = {}
        restarts: list[dict[str, Any]] = []

        def submit(r: int, episodes: int):
            run_id = f"{fleet_id}-r{r}-a{attempts[r]}"
            run_ids[r].append(run_id)
            seed = robot_seed(cfg.seed, r, attempts[r])
            return robots[r].run.remote(episodes, seed, run_id)

        pending = {submit(r, cfg.episodes): r for r in range(cfg.robots)}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            ref = done[0]
            r = pending.pop(ref)
            try:
                results[r].append(ray.get(ref))
                continue
            except ray.exceptions.RayActorError as err:
                cause = f"{type(err).__name__}: {str(err).splitlines()[0][:200]}"
            except ray.exceptions.RayTaskError as err:  # the robot's run raised: not a death
                cause = str(err.cause if getattr(err, "cause", None) is not None else err)
                lost[r] = (f"{robot_name(r)} failed after "
                           f"{len(read_robot_rows(out, r, run_ids[r]))} of {cfg.episodes} "
                           f"episodes: {cause.strip().splitlines()[-1][:300]}")
                log.error(lost[r])
                continue
            # a dead actor with no restart left never comes back: a short wait tells it apart
            # from one that was only unreachable
            alive = _wait_alive(ray, robots[r], 15.0 if attempts[r] >= cfg.restarts
                                else _RESTART_WAIT_S)
            if alive and ray.get(robots[r].pid.remote()) == pids[r]:
                # the same process, only unreachable for a while: let its run finish
                while _call(ray, robots[r].busy):
                    time.sleep(0.5)
            finished = len(read_robot_rows(out, r, run_ids[r]))
            left = cfg.episodes - finished
            if left <= 0:
                continue
            if alive and ray.get(robots[r].pid.remote()) == pids[r]:
                log.warning("%s was unreachable (%s); its run ended with %d episodes left: "
                            "resumed", robot_name(r), cause, left)
                pending[submit(r, left)] = r
                continue
            if attempts[r] >= cfg.restarts:
                lost[r] = (f"{robot_name(r)} died ({cause}) after {finished} of {cfg.episodes} "
                           f"episodes and has no restart left (restarts={cfg.restarts}); the "
                           "fleet finished without it")
                log.warning(lost[r])
                continue
            if not alive:
                lost[r] = (f"{robot_name(r)} died ({cause}) after {finished} of {cfg.episodes} "
                           f"episodes and Ray did not restart it within {_RESTART_WAIT_S:.0f} s; "
                           "the fleet finished without it")
                log.warning(lost[r])
                continue
            pids[r] = ray.get(robots[r].pid.remote())
            attempts[r] += 1
            restarts.append({"robot": r, "after_episodes": finished, "cause": cause,
                             "seed": robot_seed(cfg.seed, r, attempts[r])})
            log.warning("%s died after %d episodes (%s): restarted for its %d remaining "
                        "episodes", robot_name(r), finished, cause, left)
            pending[submit(r, left)] = r
        try:  # the host may be restarting right now
            host_stats = _call(ray, host.stats, timeout=_RESTART_WAIT_S)
        except Exception as err:  # noqa: BLE001 - the results of the robots are on disk
            log.warning("the memory host did not report its stats (%s)", err)
            host_stats = None
    finally:
        if host is not None:
            try:
                ray.get(host.close.remote(), timeout=60)
            except Exception:  # noqa: BLE001 - the host may be the one that died
                pass
            ray.kill(host)
        if started:
            ray.shutdown()
    return _write_fleet_results(cfg, out, fleet_id, run_ids, results, lost, restarts,
                                host_stats, memory_dir)


_RESTART_WAIT_S = 120.0


def _call(ray, method, *args, timeout: float = _RESTART_WAIT_S):
    """``ray.get(method.remote(*args))``, retried while the actor is unreachable (dead,
    restarting or unavailable: all ``RayActorError``) or slow, for up to ``timeout``."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            return ray.get(method.remote(*args), timeout=10)
        except (ray.exceptions.RayActorError, ray.exceptions.GetTimeoutError):
            if time.monotonic() > deadline:
                raise
            time.sleep(0.5)


def _wait_alive(ray, actor, timeout: float = _RESTART_WAIT_S) -> bool:
    """Waits until a restarting actor answers again (``False`` after ``timeout``)."""
    try:
        _call(ray, actor.pid, timeout=timeout)
    except (ray.exceptions.RayActorError, ray.exceptions.GetTimeoutError):
        return False
    return True


def _write_fleet_results(cfg, out: Path, fleet_id: str, run_ids, results, lost, restarts,
                         host_stats, memory_dir: Path):
    from rts_torchrl._io import atomic_write_json
    from rts_torchrl.deploy.deployment import config_json, open_episodes_csv
    from rts_torchrl.deploy.summary import summarize
    from rts_torchrl.fleet.replica import delay_quantiles

    curves: dict[str, list[bool]] = {}
    per_robot: dict[str, Any] = {}
    all_records: list[EpisodeRecord] = []
    fh, writer = open_episodes_csv(out / "episodes.csv", robot_columns()[1:])
    with fh:
        for r in range(cfg.robots):
            rows = read_robot_rows(out, r, set(run_ids[r]))
            records = [EpisodeRecord.from_row(row) for row in rows]
            for row in rows:
                writer.writerow({**row, "run_id": fleet_id})
            name = robot_name(r)
            curves[name] = [rec.success for rec in records]
            all_records += records
            infos = [res["info"] for res in results[r]]
            fleet = [i["fleet"] for i in infos]
            summary = summarize({"rts": records}, seed=cfg.seed)["rts"] if records else None
            robot = {"episodes": len(records), "summary": summary, "run_ids": run_ids[r],
                     "seeds": sorted({int(row["seed"]) for row in rows}),
                     "lost": lost.get(r), "fleet": fleet,
                     "memory": [i.get("memory") for i in infos]}
            atomic_write_json(robot_dir(out, r) / "results.json", robot)
            per_robot[name] = robot
    visible = [d for res in results.values() for x in res
               for d in x["info"]["fleet"].get("visible_delays", [])]
    result = {
        "run_id": fleet_id,
        "config": config_json(cfg),
        "shift": cfg.env.resolved_shift(),
        "scope": cfg.scope,
        "robots": per_robot,
        "summary": summarize({"fleet": all_records}, seed=cfg.seed)["fleet"] if all_records
        else None,
        "restarts": restarts,
        "lost": [lost[r] for r in sorted(lost)],
        "visible_delay_s": delay_quantiles(visible),
        "memory": {"dir": str(memory_dir), "partitions": host_stats},
    }
    plot_fleet_success(curves, out / "cumulative_success.png",
                       title=f"{cfg.env.task}, shift {cfg.env.resolved_shift()}, "
                             f"{cfg.robots} robots, {cfg.scope} memory")
    atomic_write_json(out / "results.json", result)
    return result
