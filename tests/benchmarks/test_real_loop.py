"""benchmarks.real_loop runs end to end in ``--quick`` (a ViT-T at 112 px, 3 loop steps at 20 Hz): its latency table
(fp32 / bf16 / int8 rows, the int8 cosine), the loop rows, and its ratio last; plus the int8 path's own contract."""

from __future__ import annotations

import re

import pytest
import torch


def test_real_loop_benchmark_quick(capsys):
    from benchmarks import real_loop
    from encoders import cpu_has_bf16

    out = real_loop.main(["--quick"])
    text = capsys.readouterr().out
    lines = text.strip().splitlines()
    assert lines[0].startswith("load average before: ")
    head = lines[1]
    assert head.startswith("cpu: ") and "matmul peak 256² fp32" in head and ", bf16 " in head
    assert ("(emulated, 256²)" in head) == (not cpu_has_bf16())
    assert lines[-1] == f"p99 period / target period (50 ms), mae_vit_tiny_112 policy: {out['ratio']:.2f}x (target <= 1.5x)"

    table = out["table"]
    assert [(r["encoder"], r["precision"]) for r in table] == [("mae_vit_tiny_112", p) for p in ("fp32", "bf16", "int8")]
    for r in table:
        if r["status"] == "skipped":  # a torch without an int8 engine
            continue
        assert r["input"] == 112 and r["gflop"] > 0 and r["floor_ms"] > 0
        assert 0 < r["p50"] and 0 < r["p99_min"] <= r["p99"] <= max(r["p99_rounds"])
        assert r["status"] in ("pass", "FAIL", "emulated", "rejected")
        assert re.search(rf"^mae_vit_tiny_112\s+112\s+[\d.]+\s+\d+\s+{r['precision']}\s+{r['n']}\s", text, re.M)
    fp32, bf16, int8 = table
    assert fp32["rounds"] == 2 and fp32["n"] == 6 and fp32["cosine"] is None  # --repeats 2 x --latency-steps 3
    if cpu_has_bf16():
        assert bf16["native"] and bf16["status"] in ("pass", "FAIL")
    else:  # emulated: measured once on --emulated-steps calls, printed as such, never a candidate
        assert not bf16["native"] and bf16["status"] == "emulated" and bf16["n"] == 1
        assert f"not native here (emulated: {bf16['p50']:.0f} ms)" in text
    if int8["status"] != "skipped":
        cos = int8["cosine"]
        assert cos["frames"] == 2 and 0.9 < cos["min"] <= cos["mean"] <= 1.0 + 1e-9
        assert int8["status"] == "rejected" if cos["min"] < 0.99 else int8["status"] in ("pass", "FAIL")
        assert f"{cos['min']:.4f}" in text
    keep, quiet = re.search(r"^keep 5 Hz on this CPU \(p99 < half the period\): (.*); in the quietest round: (.*); bf16", text,
                            re.M).groups()
    passed = [f"{r['encoder']} {r['precision']}" for r in table if r["status"] == "pass"]
    assert keep == (", ".join(passed) or "none")
    calm = [f"{r['encoder']} {r['precision']}" for r in table if r["status"] in ("pass", "FAIL") and r["p99_min"] < 25]
    assert quiet == (", ".join(calm) or "none") and set(passed) <= set(calm)
    assert all(r["p99"] < 25 for r in table if r["status"] == "pass")  # 0.5 x the 50 ms period
    if out["shipped_cosine"] is not None:
        assert out["shipped_cosine"]["min"] > 0.99 and "int8 cosine on trained weights" in text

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


def test_real_loop_int8_loop_row(capsys):
    """``--loop-precision int8`` swaps the quantized encoder into the loaded actor; ``--no-table`` skips the table."""
    from benchmarks import real_loop
    from encoders.quant import int8_available

    if not int8_available():
        pytest.skip("this torch build has no quantized engine (fbgemm / qnnpack): the PyPI wheels for x86-64 and ARM64 have one")
    out = real_loop.main(["--quick", "--no-table", "--loop-precision", "int8"])
    text = capsys.readouterr().out
    assert out["table"] == [] and "policy latency per encoder" not in text
    assert list(out["rows"])[1] == "+ mae_vit_tiny_112 int8 + controller"
    head = re.search(r"^loop policy: mae_vit_tiny_112 \(int8, (\d+) M params, ([\d.]+) GFLOP/frame", text, re.M)
    assert head and int(head.group(1)) == 5 and float(head.group(2)) > 0.4  # counted on the float encoder


def test_quantize_int8_contract():
    from encoders import create_encoder
    from encoders.quant import feature_cosine, int8_available, quantize_int8

    if not int8_available():
        pytest.skip("this torch build has no quantized engine (fbgemm / qnnpack): the PyPI wheels for x86-64 and ARM64 have one")
    enc = create_encoder("mae_vit_tiny_112", precision="fp32")
    q = quantize_int8(enc)
    assert q.precision == "int8" and enc.precision == "fp32" and q.fingerprint != enc.fingerprint
    assert not any(type(m) is torch.nn.Linear for m in q.backbone.modules())  # every Linear quantized
    assert any(type(m) is torch.nn.Linear for m in enc.backbone.modules())  # the original untouched
    frames = torch.randint(0, 256, (3, 3, 112, 112), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    out = q(frames)
    assert out.dtype == torch.float32 and out.shape == (3, enc.embed_dim)
    cos = feature_cosine(enc, q, frames)
    assert cos.shape == (3,) and bool((cos > 0.95).all()) and bool((cos <= 1 + 1e-9).all())
    assert float(feature_cosine(enc, enc, frames).min()) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="fp32"):
        quantize_int8(create_encoder("mae_vit_tiny_112", precision="bf16"))
    with pytest.raises(ValueError, match="trainable"):
        quantize_int8(create_encoder("scratch_convnet"))
