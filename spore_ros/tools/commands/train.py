"""`spore train --out DIR`: train the SporeAgent policy on generated scenes (CPU friendly, resumable, seeded).

Every field of :class:`spore_core.training.config.TrainArgs` is an option (``--n-points 256``, ``--widths 32 64 256``).
Progress goes to a tqdm bar, losses and the validation ADD AUC per epoch to ``DIR/log.csv``; running the same
command again resumes from ``DIR/checkpoint.safetensors``. ``--export PATH`` copies the best weights (and their
JSON sidecar) to PATH at the end, e.g. ``spore_core/agent/weights/spore_default.safetensors``.
"""

from __future__ import annotations

import argparse
import dataclasses
import shlex
import shutil
import sys
from pathlib import Path

from spore_ros.tools.commands import add_ray_arguments, non_negative_int, positive_int, ray_target

HELP = "train the learned refiner (imitation + PPO) on generated scenes; resumable"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from spore_core.training.config import TrainArgs, train_args_help

    helps = train_args_help()
    defaults = TrainArgs()
    for f in dataclasses.fields(TrainArgs):
        flag = "--" + f.name.replace("_", "-")
        default = getattr(defaults, f.name)
        h = f"{helps.get(f.name, '')} (default: {default})".replace("%", "%%")
        if f.name == "out":
            parser.add_argument(flag, required=True, help=helps.get("out", "").replace("%", "%%"))
        elif isinstance(default, tuple):
            parser.add_argument(flag, type=positive_int, nargs="+", default=list(default), help=h)
        else:
            kind = type(default)
            if kind is int:  # counts and seeds: >= 0; at least one epoch
                kind = positive_int if f.name == "epochs" else non_negative_int
            parser.add_argument(flag, type=kind, default=default, help=h)
    parser.add_argument("--export", default=None, help="copy the best weights (+ .json sidecar) here when done")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    add_ray_arguments(parser, "rollout worker (actor; implies --rollout-seeds scene)")
    parser.add_argument("--rollout-workers", type=positive_int, default=2, help="rollout actors with --ray (default 2)")


def run(args: argparse.Namespace) -> int:
    import json

    from spore_core.training.config import TrainArgs
    from spore_core.training.train import train

    kw = {f.name: getattr(args, f.name) for f in dataclasses.fields(TrainArgs)}
    for k in ("widths", "head_hidden"):
        kw[k] = tuple(kw[k])
    ok, ray = ray_target("train", args)
    if not ok:
        return 2
    if ray is not None:
        kw["rollout_seeds"] = "scene"  # any actor may roll out any scene
    targs = TrainArgs(**kw)
    if ray is None:
        state = train(targs, progress=not args.quiet)
    else:
        from spore_core.training.ray_rollouts import RayRollouts

        with RayRollouts(ray, args.rollout_workers) as collect:
            state = train(targs, progress=not args.quiet, collect=collect)
    out = Path(targs.out)
    print(
        f"trained {state['epoch']} epochs, {state['objects']} objects, {state['minutes']:.1f} min; "
        f"best validation ADD AUC {state['best_val_add_auc']:.1f}; log {out / 'log.csv'}"
    )
    if args.export:
        from spore_ros.tools.output_paths import OutputError, atomic_output, cannot_write, write_text_atomic

        dst = Path(args.export)
        meta = json.loads((out / "best.safetensors.json").read_text())
        meta["command"] = "spore " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if sys.argv[1:] else None
        try:
            with atomic_output(dst) as tmp:
                shutil.copyfile(out / "best.safetensors", tmp)
            write_text_atomic(str(dst) + ".json", json.dumps(meta, indent=2, default=str))
        except OSError as err:
            why = str(err) if isinstance(err, OutputError) else cannot_write(dst, err)
            print(f"spore train: --export {why}", file=sys.stderr)
            return 1
        print(f"exported {dst}")
    return 0
