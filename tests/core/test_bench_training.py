"""scripts/bench_training.py runs (smoke mode) and writes its table as JSON."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "bench_training.py"


def test_bench_training_smoke(tmp_path, capsys):
    spec = importlib.util.spec_from_file_location("bench_training", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path / "bench.json"
    mod.main(["--smoke", "--json", str(out)])
    res = json.loads(out.read_text())
    for dtype in ("float32", "float64"):
        r = res["results"][dtype]
        assert r["step_s"]["torchpromp"] > 0 and r["step_s"]["hand-written einsum"] > 0
        assert 0.0 <= r["ratios"]["validation share of a step"] <= 1.0
    assert "torchpromp / hand-written" in capsys.readouterr().out
