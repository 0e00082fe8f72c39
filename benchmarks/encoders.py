"""Encoder throughput: ``EncoderTransform`` vs the bare model, bf16 vs timm autocast, wrist-frame latency.

    python -m benchmarks.encoders            # full run (ViT-L fp32 at batch 32 takes a while on 2 cores)
    python -m benchmarks.encoders --quick    # batch 8 only, no ViT-L

Tables:

1. fp32 images/s at batch 8 and 32 for ViT-S/B/L, ResNet-50 and CLIP ViT-B-16: uint8 frames at the
   input size through ``EncoderTransform`` (preprocessing included) vs the bare backbone forward on
   already-preprocessed float tensors (target >= 0.9x);
2. ViT-B in bf16 (our ``precision="bf16"`` path through the transform) vs bare timm
   ``vit_base_patch16_224`` under bf16 autocast (target >= 1.5x), timm measured twice: interleaved
   with ours in this process (which keeps freed memory, as the recipes set it up) and in a fresh
   process with glibc as it comes (as a user runs timm); plus achieved GFLOP/s as a fraction of the
   bf16 matmul peak measured here;
3. p50/p99 latency of one wrist frame through frozen ViT-B (precision auto) + the MVP controller
   (target p99 <= 100 ms, half the 5 Hz control period).

Random weights throughout (speed does not depend on them). The ratio is printed last.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import torch

from benchmarks import in_fresh_process

os.environ.setdefault("HF_HUB_OFFLINE", "1")

MODELS = {"ViT-S": "mae_vit_small", "ViT-B": "mae_vit_base", "ViT-L": "mae_vit_large", "ResNet-50": "sup_resnet50",
          "CLIP ViT-B-16": "clip_vit_b16"}


def _paired(fa, fb, n_img: int, repeats: int) -> tuple[float, float]:
    """Images/s of ``fa()`` and ``fb()``, measured interleaved (A, B, A, B, ...) after one warm-up
    each, median of ``repeats`` calls: on a shared machine both see the same background load."""
    fa(), fb()
    ta, tb = [], []
    for _ in range(repeats):
        for fn, acc in ((fa, ta), (fb, tb)):
            t = time.perf_counter()
            fn()
            acc.append(time.perf_counter() - t)
    return n_img / statistics.median(ta), n_img / statistics.median(tb)


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def autocast_call(model, x, device: str):
    """A no-grad call of ``model(x)`` under bf16 autocast on ``device``, synced: bare timm as timed here."""

    def call():
        with torch.no_grad(), torch.autocast(device_type=device.split(":")[0], dtype=torch.bfloat16):
            model(x)
        _sync(device)

    return call


def _td(images):
    from tensordict import TensorDict

    from mvp_tr.core.keys import image_key

    return TensorDict({image_key("wrist"): images}, batch_size=images.shape[:1], device=images.device)


def _through(transform, td, device: str):
    """A call of ``transform`` on a fresh shallow copy of ``td`` (uint8 frames -> features), synced."""

    def call():
        transform(td.clone(False))
        _sync(device)

    return call


def matmul_peak(dtype: torch.dtype, device: str, n: int = 2048, repeats: int = 5) -> float:
    """Measured GFLOP/s of an n×n matmul."""
    a = torch.randn(n, n, device=device, dtype=dtype)
    b = torch.randn(n, n, device=device, dtype=dtype)
    a @ b
    _sync(device)
    t = time.perf_counter()
    for _ in range(repeats):
        a @ b
    _sync(device)
    return 2 * n ** 3 * repeats / (time.perf_counter() - t) / 1e9


def flops_per_image(model, size: int, device: str) -> float:
    """Forward FLOPs of one image (FlopCounterMode, 2 × MAC)."""
    from torch.utils.flop_counter import FlopCounterMode

    x = torch.zeros(1, 3, size, size, device=device)
    with torch.no_grad(), FlopCounterMode(display=False) as fc:
        model(x)
    return float(fc.get_total_flops())


def fp32_table(labels, batches, repeats, device):
    from encoders import EncoderTransform, create_encoder

    rows = []
    for label in labels:
        enc = create_encoder(MODELS[label], precision="fp32").to(device)
        t = EncoderTransform(enc)
        s = enc.input_size
        for bs in batches:
            imgs = torch.randint(0, 256, (bs, 3, s, s), dtype=torch.uint8, device=device)
            pre = enc.preprocess(imgs)

            def bare():
                with torch.no_grad():
                    enc.backbone(pre)
                _sync(device)

            r_t, r_b = _paired(_through(t, _td(imgs), device), bare, bs, repeats)
            rows.append((label, bs, r_t, r_b, r_t / r_b))
            print(f"  {label} bs {bs}: transform {r_t:.1f} img/s, bare {r_b:.1f} img/s", file=sys.stderr)
        del enc, t
    return rows


def _timm_autocast_worker(bs: int, repeats: int, device: str, out) -> None:
    """Bare timm ViT-B/16 under bf16 autocast as a user runs it: own process, glibc as it comes."""
    import timm

    model = timm.create_model("vit_base_patch16_224", pretrained=False, num_classes=0).eval().to(device)
    call = autocast_call(model, torch.randn(bs, 3, 224, 224, device=device), device)
    call()  # warm-up
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        call()
        times.append(time.perf_counter() - t)
    out.put(bs / statistics.median(times))


def bf16_table(batches, repeats, device):
    import timm

    from encoders import EncoderTransform, create_encoder

    enc = create_encoder("mae_vit_base", precision="bf16").to(device)
    t = EncoderTransform(enc)
    bare = timm.create_model("vit_base_patch16_224", pretrained=False, num_classes=0).eval().to(device)
    fp = flops_per_image(bare, 224, device)
    peak = matmul_peak(torch.bfloat16, device)
    rows = []
    for bs in batches:
        imgs = torch.randint(0, 256, (bs, 3, 224, 224), dtype=torch.uint8, device=device)
        r_o, r_t = _paired(_through(t, _td(imgs), device), autocast_call(bare, enc.preprocess(imgs), device), bs,
                           repeats)
        r_f = in_fresh_process(_timm_autocast_worker, bs, repeats, device)
        gflops = r_o * fp / 1e9
        rows.append((bs, r_o, r_t, r_o / r_t, gflops, gflops / peak, r_f, r_o / r_f))
        print(f"  ViT-B bf16 bs {bs}: ours {r_o:.1f} img/s, timm autocast {r_t:.1f} img/s (same process), "
              f"{r_f:.1f} img/s (own process)", file=sys.stderr)
    return rows, peak, fp


def latency(frames: int, device: str):
    from encoders import EncoderTransform, create_encoder
    from mvp_tr.core.keys import STATE, image_key
    from mvp_tr.policy import ControllerConfig, make_policy

    enc = create_encoder("mae_vit_base").to(device)  # precision auto
    t = EncoderTransform(enc)
    policy = make_policy(ControllerConfig(feature_dim=enc.embed_dim)).to(device).eval()
    td = _td(torch.randint(0, 256, (1, 3, 224, 224), dtype=torch.uint8, device=device))
    td[STATE] = torch.zeros(1, 8, device=device)
    times = []
    with torch.no_grad():
        for i in range(frames + 5):
            x = td.clone(False)
            x[image_key("wrist")] = torch.randint(0, 256, (1, 3, 224, 224), dtype=torch.uint8, device=device)
            t0 = time.perf_counter()
            policy(t(x))
            _sync(device)
            if i >= 5:
                times.append((time.perf_counter() - t0) * 1e3)
    times.sort()
    p99 = times[min(len(times) - 1, int(round(0.99 * (len(times) - 1))))]
    return statistics.median(times), p99, enc.precision


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.encoders", description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="batch 8 only, no ViT-L, fewer latency frames")
    p.add_argument("--models", default=None, help=f"comma list from {list(MODELS)}")
    p.add_argument("--batches", default="8,32")
    p.add_argument("--repeats", type=int, default=3, help="timed calls per measurement (median)")
    p.add_argument("--frames", type=int, default=100, help="latency samples")
    p.add_argument("--device", default="cpu")
    p.add_argument("--sections", default="1,2,3", help="which tables to run (1 fp32, 2 bf16, 3 latency)")
    args = p.parse_args(argv)
    labels = list(MODELS) if args.models is None else [m.strip() for m in args.models.split(",")]
    unknown = [m for m in labels if m not in MODELS]
    if unknown:
        p.error(f"unknown models {unknown}; choose from {list(MODELS)}")
    batches = [int(b) for b in args.batches.split(",")]
    if args.quick:
        labels = [m for m in labels if m != "ViT-L"]
        batches, args.frames = [8], min(args.frames, 30)
    from mvp_tr.core.runtime import keep_freed_memory

    kept = keep_freed_memory()  # as the recipes set the process up (both columns of every table share it)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"device {args.device}, torch threads {torch.get_num_threads()}, load average {load:.1f}, "
          f"repeats {args.repeats}, glibc keeps freed memory: {kept}", flush=True)

    sections = {int(x) for x in args.sections.split(",")}
    summary, ratio = [], None
    if 1 in sections:
        rows = fp32_table(labels, batches, args.repeats, args.device)
        print("\n1. fp32 images/s: EncoderTransform (uint8 in, preprocessing included) vs bare forward on preprocessed input")
        print(f"{'model':<14} {'batch':>5} {'transform':>10} {'bare':>8} {'ratio':>6}")
        for label, bs, r_t, r_b, r in rows:
            print(f"{label:<14} {bs:>5} {r_t:>10.1f} {r_b:>8.1f} {r:>5.2f}x")
        ratio = min(r[4] for r in rows)
        summary.append(f"fp32 transform/bare worst {ratio:.2f}x (target >= 0.9x)")
    if 2 in sections:
        b_rows, peak, fp = bf16_table(batches, args.repeats, args.device)
        print(f"\n2. ViT-B bf16: ours (EncoderTransform, precision=bf16) vs bare timm under bf16 autocast "
              f"({fp / 1e9:.1f} GFLOP/img; bf16 matmul peak measured {peak:.0f} GFLOP/s)")
        print("   'same proc.': timm in this process, with the recipes' allocator setting; 'own proc.': timm as a "
              "user runs it, in a fresh process with glibc as it comes")
        print(f"{'batch':>5} {'ours':>8} {'timm same proc.':>16} {'ratio':>6} {'timm own proc.':>15} {'ratio':>6} "
              f"{'GFLOP/s':>8} {'of peak':>8}")
        for bs, r_o, r_t, r, gf, frac, r_f, r_own in b_rows:
            print(f"{bs:>5} {r_o:>8.1f} {r_t:>16.1f} {r:>5.2f}x {r_f:>15.1f} {r_own:>5.2f}x {gf:>8.0f} {frac:>7.0%}")
        summary.append(f"ViT-B bf16 ours/timm-autocast worst {min(r[7] for r in b_rows):.2f}x vs timm in its own "
                       f"process, {min(r[3] for r in b_rows):.2f}x vs timm in ours (target >= 1.5x)")
    if 3 in sections:
        p50, p99, prec = latency(args.frames, args.device)
        print(f"\n3. one wrist frame through frozen ViT-B ({prec}) + MVP controller: p50 {p50:.1f} ms, p99 {p99:.1f} ms "
              f"(target p99 <= 100 ms) [{args.frames} frames]")
        summary.append(f"p99 {p99:.1f} ms (target <= 100 ms)")
    print("\nsummary: " + "; ".join(summary))
    if ratio is not None:
        print(f"ratio (EncoderTransform / bare forward, fp32, worst case): {ratio:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
