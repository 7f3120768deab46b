"""The ``torchpromp`` command line as a user reads it: --version, plain-text help
that documents every option and the exit codes, one-line usage errors."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

import torchpromp
from torchpromp.jobs.cli import _COMMANDS, build_parser, main

ROOT = Path(__file__).resolve().parents[2]
# what a help text must not contain: reStructuredText markup and documents that are not
# part of the package
_MARKUP = re.compile(r"``|:(func|meth|class|mod|attr):`|DESIGN\.md|\.\. ")


def _help(capsys, *argv) -> str:
    with pytest.raises(SystemExit) as info:
        main([*argv, "--help"])
    assert info.value.code == 0
    return capsys.readouterr().out


def test_version_from_the_installed_entry_point_module():
    r = subprocess.run([sys.executable, "-m", "torchpromp.jobs.cli", "--version"],
                       capture_output=True, text=True, env={"PYTHONPATH": str(ROOT)},
                       timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == f"torchpromp {torchpromp.__version__}"


@pytest.mark.parametrize("command", [None, *_COMMANDS])
def test_help_is_plain_text(capsys, command):
    text = _help(capsys, *([command] if command else []))
    assert not _MARKUP.search(text), _MARKUP.search(text).group(0)
    assert "exit status" in text if command in (None, "generate", "replay") else True


@pytest.mark.parametrize("command", list(_COMMANDS))
def test_every_option_has_help(command):
    parser = build_parser()._subparsers._group_actions[0].choices[command]
    for action in parser._actions:
        assert action.help, f"{command} {action.option_strings or action.dest} has no help"


def test_generate_help_states_the_exit_codes(capsys):
    text = _help(capsys, "generate")
    for code, meaning in (("0", "done"), ("2", "bad input or environment"),
                          ("3", "no trajectory was solved"), ("130", "interrupted")):
        assert re.search(rf"^\s+{code}\s+.*{meaning}", text, re.M), code
    assert re.search(r"--no-plots\s+\S", text)


@pytest.mark.parametrize("argv", [["generate"], ["generate", "--out", "x", "--n", "many"],
                                  ["replay"], ["nonsense"]])
def test_usage_errors_are_one_line_with_exit_code_2(capsys, argv):
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "error:" in err and "--help" in err


_HEAVY = ("torch", "lerobot", "pytorch_kinematics", "mcap", "numpy")
_PROBE = """
import runpy, sys
sys.argv = ["torchpromp", *sys.argv[1:]]
try:
    runpy.run_module("torchpromp.jobs.cli", run_name="__main__")
except SystemExit as exc:
    code = exc.code
print("LOADED", *[m for m in {heavy!r} if m in sys.modules], file=sys.stderr)
sys.exit(code)
"""


@pytest.mark.parametrize("argv", [["--help"], ["--version"], ["generate", "--help"],
                                  ["generate", "BAD", "--out", "OUT"],
                                  ["generate", "--out", "OUT", "--n", "0"]])
def test_help_version_and_a_bad_recipe_load_neither_torch_nor_lerobot(tmp_path, argv):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\nrobot = "nope"\n')
    argv = [str(bad) if a == "BAD" else str(tmp_path / "out") if a == "OUT" else a
            for a in argv]
    r = subprocess.run([sys.executable, "-c", _PROBE.format(heavy=_HEAVY), *argv],
                       capture_output=True, text=True, env={"PYTHONPATH": str(ROOT)},
                       timeout=120)
    assert r.returncode == (0 if "--help" in argv or "--version" in argv else 2), r.stderr
    loaded = r.stderr.rsplit("LOADED", 1)[1].split()
    assert loaded == [], f"{argv} loaded {loaded}"
    if "BAD" in " ".join(argv) or str(bad) in argv:
        assert "robot: expected one of" in r.stderr and str(bad) in r.stderr


def test_the_top_level_help_lists_what_each_command_says_of_itself():
    from torchpromp.jobs.cli import _HELP

    full = build_parser()._subparsers._group_actions[0]
    light = build_parser(None)._subparsers._group_actions[0]
    said = {a.dest: a.help for a in full._choices_actions}
    assert said == _HELP == {a.dest: a.help for a in light._choices_actions}


def test_the_package_loads_its_names_on_first_use():
    code = ("import sys, torchpromp as tp\n"
            "assert 'torch' not in sys.modules\n"
            "import torchpromp.jobs.shard  # loads the avoid subpackage, binding it on tp\n"
            "from torchpromp import ProMP, avoid\n"
            "assert tp.avoid is avoid and callable(avoid), tp.avoid\n"
            "assert sorted(set(tp.__all__) - set(dir(tp))) == []\n"
            "assert all(getattr(tp, n) is not None for n in tp.__all__)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       env={"PYTHONPATH": str(ROOT), "HF_HUB_OFFLINE": "1"}, timeout=300)
    assert r.returncode == 0, r.stderr
