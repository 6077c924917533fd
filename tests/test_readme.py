"""README's Python examples run as shown and print what README says they print."""

import contextlib
import io
import os
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), re.S)


@pytest.mark.slow
def test_readmes_python_examples_run_and_print_what_they_say(monkeypatch):
    """Each block runs from the repository's root in a fresh namespace; a print whose line ends
    in a comment (``# 16384 steps, 1.247``) prints those numbers."""
    blocks = _blocks()
    assert len(blocks) == 2, "README's two Python examples"
    monkeypatch.chdir(ROOT)
    for block in blocks:
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            exec(compile(block, "README.md", "exec"), {})
        printed = out.getvalue().strip()
        assert printed, f"the example prints nothing:\n{block}"
        said = re.search(r"print\(.*\)\s*#\s*(.+)$", block, re.M)
        if said:
            for number in re.findall(r"\d+(?:\.\d+)?", said.group(1)):
                assert number in printed, (number, printed)
    assert os.getcwd() == str(ROOT)
