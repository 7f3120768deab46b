"""The avoidance benchmarks' smoke modes run and print their tables (a script no test
runs is already broken)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("script,table", [("bench_avoid.py", "Fig. 4 ProMP"),
                                          ("bench_qp.py", "daqp on 'qp'")])
def test_smoke_mode_prints_its_table_and_json(tmp_path, script, table):
    out = tmp_path / "bench.json"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    run = subprocess.run([sys.executable, str(ROOT / "scripts" / script), "--smoke",
                          "--json", str(out)], capture_output=True, text=True, env=env,
                         cwd=ROOT, timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    assert table in run.stdout
    assert json.loads(out.read_text())
