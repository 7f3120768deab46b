"""The README's usage example runs as written."""

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def _usage_block() -> str:
    text = README.read_text()
    usage = text.split("## Usage", 1)[1]
    match = re.search(r"```python\n(.*?)```", usage, re.S)
    assert match, "README has no python block under ## Usage"
    return match.group(1)


def test_readme_usage_example_runs_and_is_short(capsys):
    code = _usage_block()
    assert len([line for line in code.splitlines() if line.strip()]) <= 15
    exec(compile(code, "README.md", "exec"), {})
    out = capsys.readouterr().out
    shape, err = out.rsplit(")", 1)
    assert "1000, 100, 2" in shape
    assert float(err) < 1e-10  # contextual model == exact conditioning here (1 point, no spread)
