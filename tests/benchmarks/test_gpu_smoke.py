"""The prepared accelerator benchmark runs end to end (``--smoke`` sizes, on the CPU)."""

from __future__ import annotations

import re

import pytest


def test_gpu_benchmark_smoke_runs_every_row(capsys):
    from benchmarks import gpu

    assert gpu.main(["--smoke", "--device", "cpu"]) == 0
    out = capsys.readouterr().out
    assert out.splitlines()[0].startswith("device: cpu")
    mae = re.search(r"^vit_tiny\s+64\s+4\s+([\d.]+)\s+([\d.]+)\s+[\d.]+\s+(\d+)%", out, re.M)
    assert mae and float(mae.group(1)) > 0 and float(mae.group(2)) > 0  # img/s, GFLOP per image
    enc = re.search(r"^mae_vit_small\s+224\s+2\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)x", out, re.M)
    assert enc and float(enc.group(1)) > 0 and float(enc.group(2)) > 0
    assert re.search(r"^MFU of MAE vit_tiny bf16 on cpu \(no accelerator\): [\d.]+% \([\d.]+ img/s\)$", out.strip(), re.M)
    row = re.search(r"^recipes.compare end to end on cpu .*\n  total ([\d.]+) s: demos [\d.]+ s, train [\d.]+ s, "
                    r"evaluate [\d.]+ s$", out, re.M)
    assert row and float(row.group(1)) > 0


def test_gpu_benchmark_refuses_cuda_without_a_card(monkeypatch):
    import torch

    from benchmarks import gpu

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)  # a machine without a card, on any machine
    with pytest.raises(SystemExit):
        gpu.main(["--device", "cuda"])
