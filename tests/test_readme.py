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


def _python_blocks() -> list[tuple[int, str]]:
    text = README.read_text()
    return [(text[:m.start()].count("\n") + 1, m.group(1))
            for m in re.finditer(r"```python\n(.*?)```", text, re.S)]


def test_every_readme_python_block_runs_as_written(tmp_path, monkeypatch):
    """Every Python example of the README runs, in order and in one namespace (as a
    reader pastes them into one session), from a fresh folder that has the repository's
    recipes (examples write under runs/, as a user's would)."""
    (tmp_path / "datasets").symlink_to(README.parent / "datasets")
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    blocks = _python_blocks()
    assert len(blocks) >= 4
    for line, code in blocks:
        exec(compile(code, f"README.md:{line}", "exec"), namespace)
