"""The ``rts`` command.

Every subcommand takes Hydra overrides, ``key=value`` (``rts deploy episodes=20
sampler=direct_replay memory.dir=mem``), composed onto one dataclass schema per command
(registered with Hydra's ConfigStore; the YAML files in ``configs/`` only pick config
groups). Bad names and values fail with one line before anything runs.

Subcommands: ``toy`` (toy end-to-end deployment), ``demos`` (record scripted ALOHA
demonstrations), ``train`` (train the reference policy), ``evaluate`` (success rate of a
checkpoint), ``deploy`` (continuous deployment, frozen base vs RtS on the same seeds),
``ablate`` (the paper's ablation studies over several seeds), ``fleet`` (N robots on Ray
sharing one success memory), ``train-critic`` /
``eval-critic`` / ``critic-failures`` (the learned progress critic), ``memory inspect`` /
``memory check`` / ``memory repair`` (a persisted success memory), ``report`` (the HTML page
of an ``rts deploy`` or ``rts ablate`` output directory: ``rts report DIR``).

A bad input — a wrong type, a number out of range, a missing or unreadable file, an output
path under a file — ends the command with one line ``rts <command>: <what is wrong>`` (exit
status 1) before any episode runs: the schema's ``__post_init__`` checks the values, then
:func:`preflight` checks the files the command reads and the paths it writes. Set
``RTS_TRACEBACK=1`` to get the traceback instead.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass, fields, is_dataclass
from pathlib import Path
from typing import Any

__all__ = ["main", "load_config", "build_config", "preflight", "COMMANDS"]

CONFIG_DIR = Path(__file__).with_name("configs")
#: config groups (directories of ``configs/``) a command may pick from
GROUPS = ("sampler", "memory")


@dataclass
class MemoryInspectConfig:
    """``rts memory inspect`` / ``check`` / ``repair``: the directory of a persisted success
    memory."""

    dir: str = ""

    def __post_init__(self) -> None:
        if not self.dir:
            raise ValueError("pass the memory directory as dir=PATH.")
        path = Path(self.dir)
        if not path.exists():
            raise FileNotFoundError(f"no directory {self.dir}; pass the memory directory as dir=PATH.")
        if not path.is_dir():
            raise ValueError(f"{self.dir} is not a directory; pass the memory directory as dir=PATH.")


def _schemas() -> dict[str, tuple[type, str | None]]:
    """command -> (schema dataclass, primary YAML of config groups or None)."""
    from rts_torchrl.critic.commands import CriticFailuresConfig, EvalCriticConfig
    from rts_torchrl.critic.training import TrainCriticConfig
    from rts_torchrl.deploy.config import AblateConfig, DeployConfig, EvaluateConfig
    from rts_torchrl.deploy.report import ReportConfig
    from rts_torchrl.deploy.toy import ToyConfig
    from rts_torchrl.envs.demos import DemosConfig
    from rts_torchrl.fleet.config import FleetConfig
    from rts_torchrl.policies.lerobot_training import LeRobotDiffusionTrainConfig
    from rts_torchrl.policies.training import TrainConfig

    return {
        "toy": (ToyConfig, "toy"),
        "demos": (DemosConfig, None),
        "train": (TrainConfig, None),
        "train-lerobot": (LeRobotDiffusionTrainConfig, None),
        "evaluate": (EvaluateConfig, None),
        "deploy": (DeployConfig, "deploy"),
        "ablate": (AblateConfig, "ablate"),
        "fleet": (FleetConfig, "fleet"),
        "train-critic": (TrainCriticConfig, None),
        "eval-critic": (EvalCriticConfig, None),
        "critic-failures": (CriticFailuresConfig, None),
        "report": (ReportConfig, None),
        "memory inspect": (MemoryInspectConfig, None),
        "memory check": (MemoryInspectConfig, None),
        "memory repair": (MemoryInspectConfig, None),
    }


def _schema_name(command: str) -> str:
    return "_schema_" + command.replace(" ", "_").replace("-", "_")


def _register(schemas) -> None:
    from hydra.core.config_store import ConfigStore

    cs = ConfigStore.instance()
    for command, (schema, _) in schemas.items():
        cs.store(name=_schema_name(command), node=schema)


def _valid_groups() -> str:
    groups = {g: sorted(p.stem for p in (CONFIG_DIR / g).glob("*.yaml")) for g in GROUPS}
    return "; ".join(f"valid {g}: {names}" for g, names in groups.items())


def _compose(command: str, overrides: list[str]):
    from hydra import compose, initialize_config_dir
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    schemas = _schemas()
    if command not in schemas:
        raise ValueError(f"unknown command {command!r}; valid: {sorted(schemas)}.")
    schema, primary = schemas[command]
    _register(schemas)
    for item in overrides:
        if item.startswith("-") or "=" not in item:
            raise ValueError(
                f"settings are passed as key=value (no flags, no positional values), got "
                f"{item!r}; e.g. {_example(schema)}."
            )
        _check_not_a_group(schema, item)
    try:
        with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
            return compose(config_name=primary or _schema_name(command), overrides=overrides)
    except (HydraException, OmegaConfBaseException) as err:
        raise ValueError(_bad_override(err, schema, primary)) from None


def _check_not_a_group(schema, item: str) -> None:
    """``video=true`` on a field that holds settings (not a config group): say how to set it."""
    key, value = item.split("=", 1)
    key = key.lstrip("+~")
    f = next((f for f in fields(schema) if f.name == key), None)
    if f is None or key in GROUPS or value.strip().startswith("{"):
        return
    sub = f.default_factory() if callable(f.default_factory) else None
    if is_dataclass(sub):
        names = [g.name for g in fields(sub)]
        raise ValueError(f"{key} holds settings, set them one by one as {key}.<name>=value "
                         f"(valid names: {names}), got {item!r}.")


def _bad_override(err: Exception, schema, primary: str | None) -> str:
    first = str(err).strip().splitlines()[0]
    hint = f"valid settings: {sorted(f.name for f in fields(schema))}"
    if primary:
        hint += f"; {_valid_groups()}"
    return f"bad setting: {first} ({hint})."


def _check_known(schema, raw: dict[str, Any], where: str) -> None:
    """Hydra's ``+key=value`` can add keys a schema does not have: refuse them."""
    valid = {f.name: f for f in fields(schema)}
    unknown = sorted(set(raw) - set(valid))
    if unknown:
        raise ValueError(f"unknown settings {unknown} in {where}; valid settings: {sorted(valid)}.")
    for name, f in valid.items():
        sub = f.default_factory() if callable(f.default_factory) else None
        if is_dataclass(sub) and isinstance(raw.get(name), dict):
            _check_known(type(sub), raw[name], f"{where}.{name}" if where else name)


def _example(schema) -> str:
    return " ".join(f"{f.name}=..." for f in fields(schema)[:2])


def load_config(command: str, overrides: list[str]) -> dict[str, Any]:
    """Composes ``command``'s config with Hydra ``overrides``; returns it as plain data.

    Raises:
        ValueError: for an unknown setting, group option or a value of the wrong type.
    """
    from omegaconf import OmegaConf

    return OmegaConf.to_container(_compose(command, overrides), resolve=True)


def build_config(command: str, overrides: list[str]):
    """``command``'s schema dataclass from ``overrides``, validated by its ``__post_init__``.

    Raises:
        ValueError: for a bad setting (unknown, wrong type, missing, out of range).
    """
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    cfg = _compose(command, overrides)
    schema, primary = _schemas()[command]
    _check_known(schema, OmegaConf.to_container(cfg), command)
    try:
        return OmegaConf.to_object(cfg)
    except OmegaConfBaseException as err:
        raise ValueError(_bad_override(err, schema, primary)) from None


# --------------------------------------------------------------------------- preflight
def _check_free(owner: str, name: str, path, overwrite: bool) -> None:
    """A dataset directory to record into: writable, and empty unless ``overwrite``."""
    from rts_torchrl.deploy.config import check_output_path

    check_output_path(owner, name, path)
    p = Path(path)
    if p.is_dir() and any(p.iterdir()) and not overwrite:
        raise FileExistsError(f"{owner}: {name} {path} is not empty; pass overwrite=true to "
                              "replace it.")


def _open_dataset(owner: str, name: str, path, cameras=()):
    from rts_torchrl.envs.demos import DemoDataset

    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{owner}: {name} {path} does not exist; record a dataset "
                                "with `rts demos`.")
    if not p.is_dir():
        raise ValueError(f"{owner}: {name} {path} is a file, not a dataset directory with a "
                         "manifest.json.")
    dataset = DemoDataset(p)
    missing = [c for c in cameras if c not in dataset.manifest.get("cameras", ())]
    if missing:
        raise ValueError(f"{owner}: cameras {missing} are not in the dataset {path} (it has "
                         f"{dataset.manifest.get('cameras')}).")
    return dataset


def preflight(command: str, cfg) -> None:
    """Checks what ``command`` reads and writes before it runs (the schema checked the values).

    Inputs must exist and load (demo datasets through
    :class:`~rts_torchrl.envs.DemoDataset`, which never unpickles; checkpoints through a
    weights-only read of their header); outputs must be creatable (no parent is a file, a
    file is not a directory); a dataset to record must be empty unless ``overwrite=true``.
    Nothing is created.

    Raises:
        ValueError / FileNotFoundError / FileExistsError: naming the setting and the path.
    """
    from rts_torchrl.deploy.config import check_output_path, check_seed, checkpoint_config

    owner = f"rts {command}"
    for name in ("seed", "shift_seed"):
        if isinstance(getattr(cfg, name, None), int):
            check_seed(owner, name, getattr(cfg, name))
    critic_fmt = "rts_torchrl.PairwiseProgressCritic/1"
    if command in ("demos", "critic-failures"):
        _check_free(owner, "out", cfg.out, cfg.overwrite)
    elif command == "train":
        _open_dataset(owner, "data", cfg.data, cfg.cameras)
        check_output_path(owner, "out", cfg.out, kind="file")
        if cfg.init_from is not None:
            checkpoint_config(cfg.init_from, owner, name="init_from")
    elif command == "train-lerobot":
        from rts_torchrl.policies._lerobot_import import LEROBOT_INSTALL, lerobot_available
        from rts_torchrl.policies.lerobot_training import is_lerobot_checkpoint

        if not lerobot_available():
            raise ValueError(f"{owner}: LeRobot is not installed; install the lerobot extra "
                             f"({LEROBOT_INSTALL}).")
        dataset = _open_dataset(owner, "data", cfg.data)
        check_output_path(owner, "out", cfg.out)
        if cfg.init_from is not None and not is_lerobot_checkpoint(cfg.init_from):
            raise ValueError(f"{owner}: init_from {cfg.init_from} is not a LeRobot "
                             "pretrained-policy directory (no config.json with a 'type').")
        if dataset.num_episodes and ("observation", "env_state") not in dataset.episode(0).keys(True):
            raise ValueError(f"{owner}: data {cfg.data} records no object poses "
                             "(observation/env_state); record it again with `rts demos`.")
    elif command == "train-critic":
        _open_dataset(owner, "data", cfg.data, cfg.cameras)
        for path in cfg.failures:
            _open_dataset(owner, "failures", path, cfg.cameras)
        check_output_path(owner, "out", cfg.out, kind="file")
    elif command == "eval-critic":
        checkpoint_config(cfg.critic, owner, name="critic", fmt=critic_fmt)
        rollouts = Path(cfg.rollouts)
        recorded = rollouts.is_file() or (rollouts / "rollouts.pt").is_file()
        if not recorded:
            if cfg.policy is None:
                raise ValueError(f"{owner}: rollouts {cfg.rollouts} holds no recording; pass "
                                 "policy=CHECKPOINT to record held-out rollouts there first.")
            checkpoint_config(cfg.policy, owner, name="policy")
            check_output_path(owner, "rollouts", cfg.rollouts)
        if cfg.out:
            check_output_path(owner, "out", cfg.out, kind="file")


# --------------------------------------------------------------------------- commands
def _write_json(path: str | os.PathLike, data: Any) -> None:
    from rts_torchrl._io import atomic_write_json

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(path, data)


def _toy(cfg) -> int:
    from rts_torchrl.deploy.deployment import new_run_id, open_episodes_csv, remove_stale_results
    from rts_torchrl.deploy.toy import run_toy_deployment, summary_table
    from rts_torchrl.envs.episodes import EpisodeRecord

    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    run_id = new_run_id()
    remove_stale_results(out, ("results.json",))
    result = {"run_id": run_id, **run_toy_deployment(cfg)}
    print(summary_table(result))
    records = result.pop("records")
    columns = [f.name for f in fields(EpisodeRecord) if f.name != "initial_state"]
    fh, writer = open_episodes_csv(out / "episodes.csv", columns)  # appended, tagged run_id
    with fh:
        for recs in records.values():
            writer.writerows({"run_id": run_id, **r.row()} for r in recs)
    _write_json(out / "results.json", result)
    print(f"wrote {out / 'results.json'} and {out / 'episodes.csv'} (run {run_id})")
    return 0


def _demos(cfg) -> int:
    from rts_torchrl.envs.demos import run_demos

    manifest = run_demos(cfg)
    print(f"stored {manifest['num_episodes']} episodes ({manifest['num_steps']} steps) in "
          f"{cfg.out}; demonstrator success {manifest['successes']}/{manifest['attempts']}")
    return 0 if manifest["num_episodes"] == cfg.episodes else 1


def _train(cfg) -> int:
    from rts_torchrl.deploy.evaluate import evaluate_policy
    from rts_torchrl.policies.training import train_reference_policy

    def evaluate(policy, *, task, action_mode, episodes, execute, shift):
        return evaluate_policy(policy, task=task, action_mode=action_mode, episodes=episodes,
                               execute=execute, shift=shift, progress=False)

    summary = train_reference_policy(cfg, evaluate=evaluate if cfg.eval_every else None)
    print(f"trained {summary['steps']} steps in {summary['minutes']:.1f} min; "
          f"final loss (EMA) {summary['final_loss_ema']:.4f}; checkpoint {summary['checkpoint']}")
    return 0


def _train_lerobot(cfg) -> int:
    from rts_torchrl.policies.lerobot_training import train_lerobot_diffusion

    summary = train_lerobot_diffusion(cfg)
    print(f"trained LeRobot DiffusionPolicy {summary['steps']} steps in {summary['minutes']:.1f} "
          f"min; final loss (EMA) {summary['final_loss_ema']:.4f}; directory {cfg.out}")
    return 0


def _evaluate(cfg) -> int:
    from rts_torchrl.deploy.evaluate import evaluate_checkpoint

    env = cfg.env
    result = evaluate_checkpoint(cfg.checkpoint, task=env.task, action_mode=env.action_mode,
                                 episodes=cfg.episodes, seed=cfg.seed, execute=cfg.execute,
                                 shift=env.shift, shift_seed=env.shift_seed,
                                 max_steps=env.max_steps, progress=cfg.progress)
    print(f"success {result['success_rate']:.3f} over {result['episodes']} episodes "
          f"(seed {cfg.seed}, shift {result['shift']}); max stage counts {result['stage_counts']}")
    if cfg.out:
        _write_json(cfg.out, result)
    return 0


def _deploy(cfg) -> int:
    from rts_torchrl.deploy.deployment import run_deployment
    from rts_torchrl.deploy.summary import summary_table

    try:
        result = run_deployment(cfg)
    except KeyboardInterrupt:
        where = f" in {cfg.memory.dir}" if cfg.memory.dir else ""
        print(f"\nrts deploy: interrupted; every episode committed before the interruption is "
              f"kept{where}, rerun with the same memory.dir to continue.", file=sys.stderr)
        return 130
    print(summary_table(result["summary"], latency=result.get("latency")))
    if "latency" not in result and "rts" in cfg.arms:
        print("decision latency RtS / base: not measured (latency.decisions=0); "
              "latency.decisions=20 times both paths on the same replayed decisions")
    out = Path(cfg.out_dir)
    n = len(result.get("videos", []))
    videos = f", {n} recorded episode{'s' if n != 1 else ''} in {out / 'videos'}" if n else ""
    print(f"wrote {out / 'results.json'}, cumulative_success.png and the rows of "
          f"run {result['run_id']} in episodes.csv{videos}")
    if "report" in result:
        print(f"report: {result['report']} (open it in a browser)")
    return 0


def _fleet(cfg) -> int:
    from rts_torchrl.deploy.summary import format_table
    from rts_torchrl.fleet.run import run_fleet

    result = run_fleet(cfg)
    rows = []
    for name, robot in result["robots"].items():
        s = robot["summary"]
        rate = "no episode" if s is None else (
            f"{s['success_rate']:.3f}  95% CI [{s['success_ci'][0]:.3f}, {s['success_ci'][1]:.3f}]")
        rows.append((f"{name} success", f"{rate}  ({robot['episodes']} episodes)"))
    s = result["summary"]
    if s is not None:
        rows.append(("fleet success", f"{s['success_rate']:.3f}  95% CI [{s['success_ci'][0]:.3f}, "
                                      f"{s['success_ci'][1]:.3f}]  ({s['episodes']} episodes)"))
    d = result["visible_delay_s"]
    if d["n"]:
        rows.append(("commit -> visible to others", f"median {1e3 * d['median']:.1f} ms, p99 "
                                                    f"{1e3 * d['p99']:.1f} ms ({d['n']} episodes)"))
    rows.append(("restarts", str(len(result["restarts"]))))
    print(format_table(rows))
    for line in result["lost"]:
        print(f"rts fleet: {line}", file=sys.stderr)
    out = Path(cfg.out_dir)
    print(f"wrote {out / 'results.json'}, cumulative_success.png, episodes.csv and robot-<r>/; "
          f"memory in {result['memory']['dir']}")
    return 0


def _ablate(cfg) -> int:
    import platform
    import shlex
    import time

    from rts_torchrl.deploy.ablation import STUDIES, ablation_table, plot_study, run_ablation
    from rts_torchrl.deploy.grid import GRIDS, grid_table, plot_grid, run_grid

    studies = cfg.study or list(STUDIES)
    start = time.time()
    plain = [s for s in studies if s not in GRIDS]
    result = {"summary": {}, "seeds": list(cfg.seeds), "episodes": cfg.episodes}
    if plain:
        result = run_ablation(cfg.deploy_config(), plain, cfg.seeds, out_dir=cfg.out_dir,
                              variants=cfg.variant or None, cached_only=cfg.cached_only,
                              progress=cfg.progress)
    grids = {g: run_grid(cfg.deploy_config(), g, cfg.seeds, out_dir=cfg.out_dir,
                         points=cfg.variant or None, cached_only=cfg.cached_only,
                         progress=cfg.progress)["summary"] for g in studies if g in GRIDS}
    result["grids"] = grids
    out = Path(cfg.out_dir)
    name = cfg.name or "_".join(studies)
    _write_json(out / f"ablation_{name}.json", result)
    command = ("rts ablate " + shlex.join(sys.argv[2:]) if sys.argv[1:2] == ["ablate"]
               else "rts ablate")
    lines = [f"Command: `{command}`", f"Seeds: {list(cfg.seeds)}; {result['episodes']} episodes "
             f"per run; machine: {platform.machine()}, {os.cpu_count()} cores; wall time "
             f"{(time.time() - start) / 60:.1f} min (cached runs are not re-run).", ""]
    for study, summary in result["summary"].items():
        plot = out / f"plot_{name}_{study}.png"
        plot_study(study, summary, plot)
        lines += [f"### {study}", "", ablation_table(study, summary), "", f"Plot: `{plot}`", ""]
    for grid, summary in grids.items():
        plot = out / f"plot_{name}_{grid}.png"
        plot_grid(summary, plot, title=f"{grid}: paired difference per setting")
        lines += [f"### {grid}", "", grid_table(summary), "", f"Plot: `{plot}`", ""]
    (out / f"tables_{name}.md").write_text("\n".join(lines))
    print("\n".join(lines))
    if cfg.report:
        from rts_torchrl.deploy.report import write_report

        print(f"report: {write_report(out)} (every study of {out} on one page)")
    return 0


def _report(cfg) -> int:
    from rts_torchrl.deploy.report import write_report

    print(f"wrote {write_report(cfg.dir, cfg.out)}")
    return 0


def _critic(command: str) -> Callable[[Any], int]:
    def run(cfg) -> int:
        from rts_torchrl.critic import commands

        runner = {"train-critic": commands.run_train_critic,
                  "eval-critic": commands.run_eval_critic,
                  "critic-failures": commands.run_critic_failures}[command]
        print(json.dumps(runner(cfg), indent=2, default=str))
        return 0

    return run


def _memory_inspect(cfg) -> int:
    import inspect

    from rts_torchrl.memory import SuccessMemory

    # read only where the memory supports it: inspecting never takes the writer's lock
    read_only = "read_only" in inspect.signature(SuccessMemory.open).parameters
    memory = SuccessMemory.open(cfg.dir, **({"read_only": True} if read_only else {}))
    print(json.dumps(memory.stats(), indent=2))
    return 0


def _memory_report(method: str) -> Callable[[Any], int]:
    """``rts memory check`` / ``repair``: ``SuccessMemory.check(dir)`` / ``.repair(dir)``'s
    report as JSON; exit status 1 when its ``"ok"`` is false."""

    def run(cfg) -> int:
        from rts_torchrl.memory import SuccessMemory

        fn = getattr(SuccessMemory, method, None)
        if fn is None:
            raise RuntimeError(f"this version of SuccessMemory has no {method}(); update "
                               "rts_torchrl.")
        report = fn(cfg.dir)
        print(json.dumps(report, indent=2, default=str))
        return 1 if isinstance(report, dict) and report.get("ok") is False else 0

    return run


COMMANDS: dict[str, tuple[Callable[[Any], int], str]] = {
    "toy": (_toy, "toy end-to-end deployment on ToyVLAEnv (base vs RtS)"),
    "demos": (_demos, "record scripted ALOHA demonstrations to disk"),
    "train": (_train, "train the reference policy on a demo dataset"),
    "train-lerobot": (_train_lerobot, "train LeRobot's DiffusionPolicy on a demo dataset"),
    "evaluate": (_evaluate, "success rate of a checkpoint with its base sampler"),
    "deploy": (_deploy, "continuous deployment: frozen base vs RtS, same seeds"),
    "ablate": (_ablate, "the paper's ablation studies over several seeds"),
    "fleet": (_fleet, "N robots deploying at once on Ray, one shared success memory"),
    "train-critic": (_critic("train-critic"), "train the pairwise progress critic"),
    "eval-critic": (_critic("eval-critic"), "evaluate the critic as a success detector"),
    "critic-failures": (_critic("critic-failures"), "record scripted failure episodes"),
    "report": (_report, "the HTML report of an rts deploy / rts ablate output directory"),
    "memory inspect": (_memory_inspect, "print the stats of a persisted memory"),
    "memory check": (_memory_report("check"), "verify a persisted memory (exit 1 if damaged)"),
    "memory repair": (_memory_report("repair"), "salvage the intact part of a damaged memory"),
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="rts", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for command, (_, help_) in COMMANDS.items():
        if " " in command:
            continue
        p = sub.add_parser(command, help=help_)
        p.add_argument("overrides", nargs="*", help="settings as key=value (Hydra overrides)")
    mem = sub.add_parser("memory", help="success-memory utilities")
    mem_sub = mem.add_subparsers(dest="memory_command", required=True)
    for name in ("inspect", "check", "repair"):
        p = mem_sub.add_parser(name, help=COMMANDS[f"memory {name}"][1])
        p.add_argument("overrides", nargs="*", help="dir=PATH")
    args, unknown = parser.parse_known_args(argv)
    command = args.command if args.command != "memory" else f"memory {args.memory_command}"
    overrides = list(args.overrides) + list(unknown)
    if command == "report" and len(overrides) == 1 and "=" not in overrides[0] and not overrides[
            0].startswith("-"):
        overrides = [f"dir={overrides[0]}"]  # rts report DIR, the one positional shorthand
    try:
        cfg = build_config(command, overrides)
        preflight(command, cfg)
        return COMMANDS[command][0](cfg)
    except _USER_ERRORS as err:
        if os.environ.get("RTS_TRACEBACK"):
            raise
        raise SystemExit(_one_line(command, err)) from None


#: what a command raises for a bad input or unusable file (a bug still raises the others)
_USER_ERRORS = (ValueError, TypeError, KeyError, OSError, RuntimeError)


def _one_line(command: str, err: BaseException) -> str:
    """``rts <command>: <message>``, on one line."""
    message = str(err.args[0]) if isinstance(err, KeyError) and err.args else str(err)
    message = " ".join(part.strip() for part in message.strip().splitlines() if part.strip())
    message = message.strip("'\"") or type(err).__name__
    prefix = f"rts {command}: "
    return message if message.startswith(prefix) else prefix + message


if __name__ == "__main__":
    sys.exit(main())
