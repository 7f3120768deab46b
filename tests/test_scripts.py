"""Every script in scripts/ runs in its smoke mode (``--smoke``, a few seconds).

A script that no test runs is already broken (scripts/policy_search_planar.py imported a
module that had moved). The test is parametrised over the files found in scripts/, so a
new script without a smoke mode fails here. Each runs as a subprocess of this checkout
(``PYTHONPATH`` = the repository), from a fresh folder (outputs with relative default
paths land there); the selected scripts run two at a time, started together by a module
fixture, and each test checks its own script's result.
"""

from __future__ import annotations

import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = sorted(p.name for p in (ROOT / "scripts").glob("*.py"))
TIMEOUT_S = 180  # per script, on a loaded 2-core machine; a smoke run takes a few seconds
PARALLEL = 2


def _run(script: str, cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])]),
        MPLBACKEND="Agg", HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1", OMP_NUM_THREADS="1")
    work = cwd / script.removesuffix(".py")
    work.mkdir()
    try:
        return subprocess.run([sys.executable, str(ROOT / "scripts" / script), "--smoke"],
                              cwd=work, env=env, capture_output=True, text=True,
                              timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired as exc:
        return subprocess.CompletedProcess(exc.cmd, -1, exc.stdout or "",
                                           f"timed out after {TIMEOUT_S} s")


@pytest.fixture(scope="module")
def smoke_runs(request, tmp_path_factory) -> dict[str, subprocess.CompletedProcess]:
    """The smoke runs of the scripts this session selected, two at a time."""
    wanted = [item.callspec.params["script"] for item in request.session.items
              if getattr(item, "originalname", None) == "test_script_runs_in_smoke_mode"]
    cwd = tmp_path_factory.mktemp("scripts")
    with ThreadPoolExecutor(PARALLEL) as pool:
        return dict(zip(wanted, pool.map(lambda s: _run(s, cwd), wanted), strict=True))


def test_scripts_are_found():
    assert "policy_search_planar.py" in SCRIPTS and len(SCRIPTS) >= 10


@pytest.mark.parametrize("script", SCRIPTS)
def test_script_runs_in_smoke_mode(script, smoke_runs):
    assert '"--smoke"' in (ROOT / "scripts" / script).read_text(), (
        f"scripts/{script} has no --smoke mode (every script needs one that finishes in a "
        "few seconds; this test runs it)")
    res = smoke_runs[script]
    tail = (res.stdout[-2000:] + "\n" + res.stderr[-3000:]).strip()
    assert res.returncode == 0, f"scripts/{script} --smoke exited {res.returncode}:\n{tail}"
