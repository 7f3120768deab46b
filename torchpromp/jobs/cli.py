"""The ``torchpromp`` command line. Each subcommand lives in its own module and
registers itself through ``add_parser(subparsers)``; this file wires them, gives
every subcommand a plain-text description, loads only the module of the command
that runs (``torchpromp --help`` and ``--version`` load none, nor torch), and keeps
the exit-status promise:
0 done, 2 bad input or environment (one line on stderr, no traceback), 3 (generate)
finished without a solved trajectory, 130 interrupted, 143 (generate) terminated."""

from __future__ import annotations

import argparse
import importlib
import sys

# subcommand -> module providing add_parser(subparsers, name) and run(args) -> int
_COMMANDS = {
    "demo": "torchpromp.jobs.demo",
    "generate": "torchpromp.jobs.generate_cli",
    "replay": "torchpromp.jobs.replay",
    "fig4": "torchpromp.jobs.fig4",
}
# each command's one-line help, for the list in ``torchpromp --help`` without loading
# the modules (a test checks that they say what their add_parser says)
_HELP = {
    "demo": "build, condition and plot a demonstration-free WAM ProMP",
    "generate": "generate a trajectory dataset from a recipe",
    "replay": "summarise (and plot, or recover) an MCAP recording",
    "fig4": "reproduce the paper's Figure 4 (PNG + JSON)",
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


def build_parser(command: str | None = "*") -> argparse.ArgumentParser:
    """The parser with every command's options (``"*"``), or only ``command``'s (its
    module alone is loaded; None: none), the others listed by name and help only."""
    parser = _Parser(prog="torchpromp", description=DESCRIPTION, epilog=EPILOG,
                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=_version())
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND",
                                parser_class=_Parser)
    for name, module in _COMMANDS.items():
        if command not in (name, "*"):
            sub.add_parser(name, help=_HELP[name])
            continue
        importlib.import_module(module).add_parser(sub, name)
        if name in _DESCRIPTIONS:
            p = sub.choices[name]
            p.description = _DESCRIPTIONS[name]
            p.formatter_class = argparse.RawDescriptionHelpFormatter
    return parser


def _command(argv: list[str]) -> str | None:
    """The subcommand ``argv`` names (its first word; the top level has only flags)."""
    return next((a for a in argv if not a.startswith("-")), None)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        args = build_parser(_command(argv)).parse_args(argv)
        module = importlib.import_module(_COMMANDS[args.command])
        return int(module.run(args) or 0)
    except KeyboardInterrupt:  # the commands report their own; this is the rest
        print("\ntorchpromp: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
