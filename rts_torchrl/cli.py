"""The ``rts`` command.

``rts toy [overrides]`` runs the toy end-to-end deployment (base vs RtS, same seeds) and
writes ``results.json`` and ``episodes.csv``; ``rts memory inspect DIR`` prints the stats
of a persisted success memory. Overrides use Hydra syntax (``key=value``,
``sampler=direct_replay``).
"""

from __future__ import annotations

import argparse
import csv
import json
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
        samplers = sorted(p.stem for p in (CONFIG_DIR / "sampler").glob("*.yaml"))
        raise SystemExit(f"rts: bad override: {err}\nvalid samplers: {samplers}") from None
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
    mem = sub.add_parser("memory", help="success-memory utilities")
    mem_sub = mem.add_subparsers(dest="memory_command", required=True)
    inspect = mem_sub.add_parser("inspect", help="print the stats of a persisted memory")
    inspect.add_argument("directory")
    inspect.set_defaults(func=_memory_inspect)
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
