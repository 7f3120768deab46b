"""The ``torchpromp`` command line. Each subcommand lives in its own module and
registers itself through ``add_parser(subparsers)``; this file wires them, gives
every subcommand a plain-text description, and keeps the exit-status promise:
0 done, 2 bad input or environment (one line on stderr, no traceback), 3 (generate)
finished without a solved trajectory, 130 interrupted, 143 (generate) terminated."""

from __future__ import annotations

import argparse
import importlib
import sys

# subcommand -> module providing add_parser(subparsers, name) and run(args) -> int
_COMMANDS = {
    "demo": "torchpromp.jobs.demo",
    "generate": "torchpromp.jobs.generate",
    "replay": "torchpromp.jobs.replay",
    "fig4": "torchpromp.jobs.fig4",
}

DESCRIPTION = """\
Probabilistic Movement Primitives in PyTorch: demonstration-free contextual ProMPs
with obstacle avoidance (after Colome & Torras).

Run 'torchpromp COMMAND --help' for a command's options."""

EPILOG = """\
exit status: 0 done; 2 bad input or environment (one line on stderr);
3 generate finished but solved no trajectory; 130 interrupted (Ctrl-C);
143 generate terminated (SIGTERM)."""

# Plain-text descriptions of the commands whose modules keep developer docstrings
# (generate and replay write their own).
_DESCRIPTIONS = {
    "demo": """\
Build a 7-DoF, 20-basis ProMP for a Barrett WAM from a start and a goal
posture (paper Algorithm 2), condition it on two via-points drawn from its own
marginals (Eqs. 4-6, with the product of Eqs. 7-8 beside it) and on a batch of
single via-points, and write prior.png, conditioned.png and summary.json into
--out.""",
    "fig4": """\
Reproduce the paper's Figure 4 as OUT/fig4.png and OUT/fig4.json: a 2-DoF
primitive (12 basis functions, one fixed point), a contextual model fitted on
500 synthetic samples, conditioned on a new point, then Eq. 16 with D = 0.15,
b = 1 and the metrics v = (1,1), (8,1), (1,0), each with and without the
Mahalanobis bound. The JSON records the obstacle scan and the choices the paper
leaves open (per-DoF prior variance, obstacle position).""",
}


class _Parser(argparse.ArgumentParser):
    """Usage errors as one line (and exit status 2), like every other error."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _version() -> str:
    from .. import __version__

    return f"torchpromp {__version__}"


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="torchpromp", description=DESCRIPTION, epilog=EPILOG,
                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=_version())
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND",
                                parser_class=_Parser)
    for name, module in _COMMANDS.items():
        importlib.import_module(module).add_parser(sub, name)
        if name in _DESCRIPTIONS:
            p = sub.choices[name]
            p.description = _DESCRIPTIONS[name]
            p.formatter_class = argparse.RawDescriptionHelpFormatter
    return parser


def main(argv: list[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
        module = importlib.import_module(_COMMANDS[args.command])
        return int(module.run(args) or 0)
    except KeyboardInterrupt:  # the commands report their own; this is the rest
        print("\ntorchpromp: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
