"""The ``rts`` command.

``rts toy [overrides]`` runs the toy end-to-end deployment (base vs RtS, same seeds) and
writes ``results.json`` and ``episodes.csv``; ``rts demos`` records scripted ALOHA
demonstrations; ``rts train [overrides]`` trains the reference policy on them;
``rts deploy [--memory DIR] [overrides]`` runs the continuous deployment (frozen base vs
RtS on the same seeds) and ``rts memory inspect DIR`` prints the stats of a persisted success memory. Overrides use Hydra syntax (``key=value``,
``sampler=direct_replay``).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
from pathlib import Path

__all__ = ["main", "load_config"]

CONFIG_DIR = Path(__file__).with_name("configs")


def load_config(name: str, overrides: list[str]):
    """Composes ``configs/<name>.yaml`` with Hydra overrides; unknown groups fail early."""
    from hydra import compose, initialize_config_dir
    from hydra.errors import HydraException
    from omegaconf import OmegaConf

    try:
        with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
            cfg = compose(config_name=name, overrides=overrides)
    except HydraException as err:
        groups = {g: sorted(p.stem for p in (CONFIG_DIR / g).glob("*.yaml"))
                  for g in ("sampler", "memory")}
        valid = "\n".join(f"valid {g}: {names}" for g, names in groups.items())
        raise SystemExit(f"rts: bad override: {err}\n{valid}") from None
    return OmegaConf.to_container(cfg, resolve=True)


def _toy(args: argparse.Namespace) -> int:
    from rts_torchrl.deploy.toy import ToyConfig, run_toy_deployment, summary_table
    from rts_torchrl.modules.samplers import SAMPLERS

    raw = load_config("toy", args.overrides)
    sampler = raw.pop("sampler")
    out_dir = Path(raw.pop("out_dir"))
    if sampler["name"] not in SAMPLERS:
        raise SystemExit(f"rts: unknown sampler {sampler['name']!r}; valid: {sorted(SAMPLERS)}")
    unknown = sorted(set(raw) - set(ToyConfig.__dataclass_fields__))
    if unknown:
        raise SystemExit(
            f"rts toy: unknown settings {unknown}; valid: {sorted(ToyConfig.__dataclass_fields__)}"
        )
    cfg = ToyConfig(**raw, sampler=sampler["name"])
    result = run_toy_deployment(cfg)
    print(summary_table(result))
    out_dir.mkdir(parents=True, exist_ok=True)
    episodes = result.pop("episodes")
    with open(out_dir / "results.json", "w") as f:
        json.dump(result, f, indent=2)
    with open(out_dir / "episodes.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["arm", "episode", "seed", "success", "prior_fraction", "mean_t0",
                         "latency_s", "memory_size"])
        for arm, recs in episodes.items():
            for i, (seed, rec) in enumerate(zip(result["seeds"], recs)):
                writer.writerow([arm, i, seed, int(rec["success"]), rec["prior_fraction"],
                                 rec["mean_t0"], rec["latency"], rec["memory_size"]])
    print(f"wrote {out_dir / 'results.json'} and {out_dir / 'episodes.csv'}")
    return 0


def _demos(args: argparse.Namespace) -> int:
    from rts_torchrl.envs import TASKS, AlohaBimanualEnv, parse_shifts
    from rts_torchrl.envs.demos import make_demonstrator, record_demos
    from rts_torchrl.envs.shifts import shift_arguments

    if args.task not in TASKS:
        raise SystemExit(f"rts demos: unknown task {args.task!r}; valid tasks: {list(TASKS)}")
    try:
        shift = parse_shifts(shift_arguments(args.shift))
    except ValueError as err:
        raise SystemExit(f"rts demos: {err}") from None
    h, _, w = args.image_size.partition("x")
    cameras = tuple(c for c in args.cameras.split(",") if c)

    def make_env():
        return AlohaBimanualEnv(args.task, action_mode=args.action_mode, cameras=cameras,
                                image_size=(int(h), int(w)), max_steps=args.max_steps, shift=shift)

    try:
        manifest = record_demos(
            make_env, make_demonstrator(args.task, args.action_mode, shift=shift, max_steps=args.max_steps),
            args.episodes, args.out,
            seed=args.seed, keep_failures=args.keep_failures, overwrite=args.overwrite,
        )
    except FileExistsError as err:
        raise SystemExit(str(err)) from None
    print(
        f"stored {manifest['num_episodes']} episodes ({manifest['num_steps']} steps) in {args.out}; "
        f"demonstrator success {manifest['successes']}/{manifest['attempts']}"
    )
    return 0 if manifest["num_episodes"] == args.episodes else 1


def _train(args: argparse.Namespace) -> int:
    from rts_torchrl.policies.training import TrainConfig, train_reference_policy

    raw = load_config("train", args.overrides)
    unknown = sorted(set(raw) - set(TrainConfig.__dataclass_fields__))
    if unknown:
        raise SystemExit(f"rts train: unknown settings {unknown}; valid: {sorted(TrainConfig.__dataclass_fields__)}")
    summary = train_reference_policy(TrainConfig(**raw))
    print(f"trained {summary['steps']} steps in {summary['minutes']:.1f} min; "
          f"final loss (EMA) {summary['final_loss_ema']:.4f}; checkpoint {summary['checkpoint']}")
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    from rts_torchrl.deploy.evaluate import DEFAULT_SHIFTS, evaluate_checkpoint
    from rts_torchrl.envs.shifts import shift_arguments

    if args.shift == ["default"]:
        shift = DEFAULT_SHIFTS[args.task]
    elif args.shift == ["none"]:
        shift = None
    else:
        shift = shift_arguments(args.shift)
    result = evaluate_checkpoint(args.checkpoint, task=args.task, action_mode=args.action_mode,
                                 episodes=args.episodes, seed=args.seed, execute=args.execute,
                                 shift=shift)
    print(f"success {result['success_rate']:.3f} over {result['episodes']} episodes "
          f"(seeds {result['seeds'][0]}..{result['seeds'][1]}, shift {shift}); "
          f"max stage counts {result['stage_counts']}")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(result, indent=2))
    return 0


def _deploy(args: argparse.Namespace) -> int:
    from rts_torchrl.deploy.deployment import (
        DeployConfig,
        run_deployment,
        summary_table,
        validate_config,
    )

    overrides = list(args.overrides)
    if args.memory:
        overrides.append(f"memory.dir={args.memory}")
    raw = load_config("deploy", overrides)
    try:
        cfg = DeployConfig.from_dict(raw)
        validate_config(cfg)
    except (ValueError, FileNotFoundError) as err:
        raise SystemExit(str(err)) from None
    try:
        result = run_deployment(cfg)
    except KeyboardInterrupt:
        where = f" in {cfg.memory.dir}" if cfg.memory.dir else ""
        print(f"\nrts deploy: interrupted; every episode committed before the interruption is "
              f"kept{where}, rerun with the same --memory to continue.", file=sys.stderr)
        return 130
    print(summary_table(result["summary"]))
    print(f"wrote {Path(cfg.out_dir) / 'results.json'}, episodes.csv and cumulative_success.png")
    return 0


def _ablate(args: argparse.Namespace) -> int:
    import platform
    import time

    from rts_torchrl.deploy.ablation import STUDIES, ablation_table, plot_study, run_ablation

    studies = args.study or list(STUDIES)
    bad = sorted(set(studies) - set(STUDIES))
    if bad:
        raise SystemExit(f"rts ablate: unknown studies {bad}; valid studies: {sorted(STUDIES)}.")
    seeds = [int(s) for s in args.seeds.split(",") if s]
    if not seeds:
        raise SystemExit("rts ablate: --seeds needs at least one seed.")
    raw = load_config("deploy", list(args.overrides) + [f"episodes={args.episodes}"])
    start = time.time()
    try:
        result = run_ablation(raw, studies, seeds, out_dir=args.out, variants=args.variant,
                              cached_only=args.cached_only)
    except ValueError as err:
        raise SystemExit(str(err)) from None
    out = Path(args.out)
    name = args.name or "_".join(studies)
    (out / f"ablation_{name}.json").write_text(json.dumps(result, indent=2))
    import shlex

    command = ("rts ablate " + shlex.join(sys.argv[2:]) if sys.argv[1:2] == ["ablate"]
               else "rts ablate")
    lines = [f"Command: `{command}`", f"Seeds: {seeds}; {result['episodes']} episodes per run; "
             f"machine: {platform.machine()}, {os.cpu_count()} cores; wall time "
             f"{(time.time() - start) / 60:.1f} min (cached runs are not re-run).", ""]
    for study, summary in result["summary"].items():
        plot = out / f"plot_{name}_{study}.png"
        plot_study(study, summary, plot)
        lines += [f"### {study}", "", ablation_table(study, summary), "", f"Plot: `{plot}`", ""]
    (out / f"tables_{name}.md").write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


def _memory_inspect(args: argparse.Namespace) -> int:
    path = Path(args.directory)
    meta_path = path / "memory.json"
    if not meta_path.exists():
        raise SystemExit(f"rts memory inspect: {path} holds no success memory (no memory.json).")
    from rts_torchrl.memory import SuccessMemory

    meta = json.loads(meta_path.read_text())
    memory = SuccessMemory(meta["key_dim"], meta["horizon"], meta["action_dim"],
                           capacity=meta["capacity"], directory=path)
    print(json.dumps(memory.stats(), indent=2))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="rts", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    toy = sub.add_parser("toy", help="toy end-to-end deployment on ToyVLAEnv (base vs RtS)")
    toy.add_argument("overrides", nargs="*", help="Hydra overrides, e.g. episodes=100")
    toy.set_defaults(func=_toy)
    demos = sub.add_parser("demos", help="record scripted ALOHA demonstrations to disk")
    demos.add_argument("--task", required=True)
    demos.add_argument("--episodes", type=int, default=50)
    demos.add_argument("--out", required=True)
    demos.add_argument("--action-mode", default="joint", choices=["joint", "ee"])
    demos.add_argument("--cameras", default="top,left_wrist,right_wrist")
    demos.add_argument("--image-size", default="96x128", help="HxW")
    demos.add_argument("--max-steps", type=int, default=400)
    demos.add_argument("--shift", action="append", help="NAME=MAGNITUDE (repeatable)")
    demos.add_argument("--seed", type=int, default=0)
    demos.add_argument("--keep-failures", action="store_true")
    demos.add_argument("--overwrite", action="store_true")
    demos.set_defaults(func=_demos)
    train = sub.add_parser("train", help="train the reference policy on a demo dataset")
    train.add_argument("overrides", nargs="*", help="Hydra overrides, e.g. steps=500")
    train.set_defaults(func=_train)
    ev = sub.add_parser("evaluate", help="success rate of a checkpoint with its base sampler")
    ev.add_argument("--checkpoint", required=True)
    ev.add_argument("--task", default="transfer_cube")
    ev.add_argument("--action-mode", default="ee", choices=["joint", "ee"])
    ev.add_argument("--episodes", type=int, default=50)
    ev.add_argument("--seed", type=int, default=10_000)
    ev.add_argument("--execute", type=int, default=10, help="actions executed per chunk")
    ev.add_argument("--shift", action="append", default=None,
                    help="'default', 'none', or NAME=MAGNITUDE (repeatable)")
    ev.add_argument("--out", default=None, help="write the per-episode results as JSON")
    ev.set_defaults(func=_evaluate)
    dep = sub.add_parser("deploy", help="continuous deployment: frozen base vs RtS, same seeds")
    dep.add_argument("--memory", default=None,
                     help="persist the success memory in this directory (a rerun continues it)")
    dep.add_argument("overrides", nargs="*", help="Hydra overrides, e.g. episodes=20 sampler=direct_replay")
    dep.set_defaults(func=_deploy)
    abl = sub.add_parser("ablate", help="the paper's ablation studies over several seeds")
    abl.add_argument("--study", action="append", default=None,
                     help="component, memory, t0, capacity, sensitivity, default_shift_tries "
                          "(repeatable; default all)")
    abl.add_argument("--variant", action="append", default=None,
                     help="run only these variants of the studies (repeatable)")
    abl.add_argument("--seeds", default="10000,20000,30000", help="comma-separated deployment seeds")
    abl.add_argument("--episodes", type=int, default=40, help="episodes per run")
    abl.add_argument("--out", default="outputs/ablate",
                     help="run cache and tables (ablation_NAME.json, tables_NAME.md)")
    abl.add_argument("--name", default=None, help="name of the tables (default: the studies)")
    abl.add_argument("--cached-only", action="store_true",
                     help="run nothing: tables from the runs already cached under --out")
    abl.add_argument("overrides", nargs="*", help="Hydra overrides of the deploy config")
    abl.set_defaults(func=_ablate)
    from rts_torchrl.policies.critic_training import add_critic_parser

    add_critic_parser(sub)
    mem = sub.add_parser("memory", help="success-memory utilities")
    mem_sub = mem.add_subparsers(dest="memory_command", required=True)
    inspect = mem_sub.add_parser("inspect", help="print the stats of a persisted memory")
    inspect.add_argument("directory")
    inspect.set_defaults(func=_memory_inspect)
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
