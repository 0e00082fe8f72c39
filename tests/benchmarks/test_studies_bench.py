"""benchmarks.studies runs end to end on its smallest grid (slow: nine recipe processes)."""

from __future__ import annotations

import re

import pytest


@pytest.mark.slow
def test_studies_benchmark_quick_grid(capsys):
    from benchmarks import studies

    ratio = studies.main(["--quick"])
    out = capsys.readouterr().out
    assert ratio > 0 and out.strip().splitlines()[-1] == f"study / serial speed: {ratio:.2f}x (target >= 1.6x)"
    assert re.search(r"^serial: one recipes.compare per cell\s+8\s+[\d.]+$", out, re.M)
    assert re.search(r"^study: sample_complexity, joblib x2, shared cache\s+8\s+[\d.]+$", out, re.M)
    assert out.startswith("cpu: ")
