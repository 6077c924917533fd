"""The experiment scripts, run as a user runs them, on small budgets."""

import csv
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def run(*args, check=True):
    return subprocess.run([sys.executable, *args], cwd=ROOT, capture_output=True, text=True, check=check)


def test_phase_mismatch_writes_table_and_figure(tmp_path):
    out = run("experiments/phase_mismatch.py", "--out", str(tmp_path), "--steps", "40")
    assert "lag" in out.stdout
    with open(tmp_path / "phase_mismatch.csv") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == ["lag_steps", "mean_displacement_per_step", "ratio_to_single", "gap_min", "gap_max"]
    assert [int(r["lag_steps"]) for r in rows] == [-1, 0, 1, 2, 3]
    assert float(rows[0]["ratio_to_single"]) == 1.0 and float(rows[0]["mean_displacement_per_step"]) > 0
    for r in rows[1:]:
        assert float(r["gap_min"]) == pytest.approx(6.0, abs=1e-6)
        assert float(r["gap_max"]) > 6.0
        ratio = float(r["ratio_to_single"])
        assert ratio == pytest.approx(float(r["mean_displacement_per_step"]) / float(rows[0]["mean_displacement_per_step"]))
    assert (tmp_path / "phase_mismatch.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_phase_mismatch_rejects_bad_arguments(tmp_path):
    bad = run("experiments/phase_mismatch.py", "--out", str(tmp_path), "--steps", "41", check=False)
    assert bad.returncode != 0 and "41" in bad.stderr
