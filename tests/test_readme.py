"""The README's Python code blocks run as written (from the repository root), so they cannot go stale."""
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BLOCKS = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), flags=re.S)


def test_readme_has_python_examples():
    assert len(BLOCKS) >= 2


@pytest.mark.parametrize("i", range(len(BLOCKS)))
def test_readme_python_block_runs(i, monkeypatch, capsys):
    monkeypatch.chdir(ROOT)
    namespace = {"__name__": f"readme_block_{i}"}
    exec(compile(BLOCKS[i], f"README.md python block {i}", "exec"), namespace)
    if "records" in namespace:  # the closed-loop example: MuJoCo's trials ran and were measured
        assert len(namespace["records"]) == 2 and all("success" in r for r in namespace["records"])
