"""The ``torchpromp`` command line. Each subcommand lives in its own module and
registers itself through ``add_parser(subparsers)``; this file only wires them."""

from __future__ import annotations

import argparse
import importlib
import sys

# subcommand -> module providing add_parser(subparsers) and run(args) -> int
_COMMANDS = {
    "demo": "torchpromp.jobs.demo",
    "generate": "torchpromp.jobs.generate",
    "replay": "torchpromp.jobs.replay",
    "fig4": "torchpromp.jobs.fig4",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="torchpromp", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    for name, module in _COMMANDS.items():
        importlib.import_module(module).add_parser(sub, name)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    module = importlib.import_module(_COMMANDS[args.command])
    return int(module.run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
