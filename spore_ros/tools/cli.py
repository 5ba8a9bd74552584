"""`spore` command line: one sub-command per module in :mod:`spore_ros.tools.commands`.

Each command module defines ``HELP`` (one line), ``add_arguments(parser)`` and ``run(args) -> int``. Modules
are imported lazily so that ``spore --help`` stays fast and a broken optional command cannot break the others.
"""

from __future__ import annotations

import argparse
import importlib
import sys

#: sub-command -> module under spore_ros.tools.commands
COMMANDS = {
    "demo": "demo",
    "generate": "generate",
    "train": "train",
    "make-bag": "make_bag",
    "replay": "replay",
    "convert": "convert",
    "eval": "evaluate",
}


def _load(name: str):
    return importlib.import_module(f"spore_ros.tools.commands.{COMMANDS[name]}")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(prog="spore", description="SporeAgent multi-object pose refinement tools")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    chosen = next((a for a in argv if not a.startswith("-")), None)
    for name in COMMANDS:
        if name == chosen:
            module = _load(name)
            p = sub.add_parser(name, help=module.HELP, description=module.HELP)
            module.add_arguments(p)
            p.set_defaults(_run=module.run)
        else:
            sub.add_parser(name, help=f"see `spore {name} --help`", add_help=False)
    args = parser.parse_args(argv)
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:  # Ctrl-C: outputs are atomic, so what was there before is intact
        print(f"spore {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
