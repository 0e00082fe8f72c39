"""benchmarks.real_loop runs end to end on tiny settings (a ViT-tiny, 3 steps at 20 Hz) and prints its ratio last."""

from __future__ import annotations

import re


def test_real_loop_benchmark_tiny(capsys):
    from benchmarks import real_loop

    out = real_loop.main(["--encoder", "mae_vit_tiny_112", "--steps", "3", "--warmup", "1", "--control-dt", "0.05",
                          "--peak-size", "256"])
    text = capsys.readouterr().out
    lines = text.strip().splitlines()
    assert text.startswith("cpu: ") and "matmul peak 256² fp32" in lines[0]
    assert lines[-1] == f"p99 period / target period (50 ms), mae_vit_tiny_112 policy: {out['ratio']:.2f}x (target <= 1.5x)"
    rows = out["rows"]
    assert list(rows)[0] == "fake arm + camera, zero-cost actor"
    assert re.fullmatch(r"\+ mae_vit_tiny_112 (fp32|bf16) \+ controller", list(rows)[1])  # bf16 only where native
    for r in rows.values():
        assert r["steps"] == 3 and r["n"] == 3  # one measured period per step of the env's RateLoop
        assert 0 < r["p50_ms"] <= r["p99_ms"] <= r["max_ms"] and r["p50_ms"] >= 50 * 0.9  # paced: not early
        assert 0 <= r["lat_p50"] <= r["lat_p99"]
    assert rows["fake arm + camera, zero-cost actor"]["lat_p99"] < rows[list(rows)[1]]["lat_p50"]  # the ViT costs
    assert re.search(r"^fake arm \+ camera, zero-cost actor\s+[\d.]+\s+[\d.]+\s+[\d.]+\s+\d+/3", text, re.M)
    assert out["ratio"] == rows[list(rows)[1]]["p99_ms"] / 50
