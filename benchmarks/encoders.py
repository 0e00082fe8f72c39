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
   (target p99 <= 100 ms, half the 5 Hz control period);
4. ``--sections 4`` (not in the default run): frozen timm ViT-S/B forward, img/s of (a) bf16
   Linears prepacked for oneDNN with GELU fused (torch-private ``torch.ops.mkldnn`` kernels, the
   path ``encoders._bf16`` used to take), (b) bf16 autocast, (c) fp32, with the CPU model and the
   measured fp32 / bf16 matmul peaks; the gain of (a) over the better of (b) and (c) decides
   whether a private-op path earns its place in product code (keep it only if >= 1.2x).

Random weights throughout (speed does not depend on them). The ratio is printed last.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import torch
import torch.nn as nn

from benchmarks import in_fresh_process

os.environ.setdefault("HF_HUB_OFFLINE", "1")

MODELS = {"ViT-S": "mae_vit_small", "ViT-B": "mae_vit_base", "ViT-L": "mae_vit_large", "ResNet-50": "sup_resnet50",
          "CLIP ViT-B-16": "clip_vit_b16"}


def paired_timing(fa, fb, n_img: int, repeats: int) -> tuple[float, float]:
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


def _interleaved(fns, n_img: int, repeats: int) -> list[float]:
    """Images/s of each of ``fns``, called round-robin after one warm-up each, median of ``repeats``."""
    for fn in fns:
        fn()
    times = [[] for _ in fns]
    for _ in range(repeats):
        for fn, acc in zip(fns, times):
            t = time.perf_counter()
            fn()
            acc.append(time.perf_counter() - t)
    return [n_img / statistics.median(acc) for acc in times]


def sync_device(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def autocast_call(model, x, device: str):
    """A no-grad call of ``model(x)`` under bf16 autocast on ``device``, synced: bare timm as timed here."""

    def call():
        with torch.no_grad(), torch.autocast(device_type=device.split(":")[0], dtype=torch.bfloat16):
            model(x)
        sync_device(device)

    return call


def frames_td(images):
    from tensordict import TensorDict

    from mvp_tr.core.keys import image_key

    # the encoder's [B, 3, H, W] frames seen in the env's [B, H, W, 3] layout (a view: the same bytes)
    return TensorDict({image_key("wrist"): images.permute(0, 2, 3, 1)}, batch_size=images.shape[:1], device=images.device)


def transform_call(transform, td, device: str):
    """A call of ``transform`` on a fresh shallow copy of ``td`` (uint8 frames -> features), synced."""

    def call():
        transform(td.clone(False))
        sync_device(device)

    return call


def matmul_peak(dtype: torch.dtype, device: str, n: int = 2048, repeats: int = 5) -> float:
    """Measured GFLOP/s of an n×n matmul."""
    a = torch.randn(n, n, device=device, dtype=dtype)
    b = torch.randn(n, n, device=device, dtype=dtype)
    a @ b
    sync_device(device)
    t = time.perf_counter()
    for _ in range(repeats):
        a @ b
    sync_device(device)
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
                sync_device(device)

            r_t, r_b = paired_timing(transform_call(t, frames_td(imgs), device), bare, bs, repeats)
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
        r_o, r_t = paired_timing(transform_call(t, frames_td(imgs), device), autocast_call(bare, enc.preprocess(imgs), device), bs,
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
    from mvp_tr.config import ControllerConfig
    from mvp_tr.policy import make_policy

    enc = create_encoder("mae_vit_base").to(device)  # precision auto
    t = EncoderTransform(enc)
    policy = make_policy(ControllerConfig(feature_dim=enc.embed_dim)).to(device).eval()
    td = frames_td(torch.randint(0, 256, (1, 3, 224, 224), dtype=torch.uint8, device=device))
    td[STATE] = torch.zeros(1, 8, device=device)
    times = []
    with torch.no_grad():
        for i in range(frames + 5):
            x = td.clone(False)
            x[image_key("wrist")] = torch.randint(0, 256, (1, 224, 224, 3), dtype=torch.uint8, device=device)
            t0 = time.perf_counter()
            policy(t(x))
            sync_device(device)
            if i >= 5:
                times.append((time.perf_counter() - t0) * 1e3)
    times.sort()
    p99 = times[min(len(times) - 1, int(round(0.99 * (len(times) - 1))))]
    return statistics.median(times), p99, enc.precision


def cpu_model() -> str:
    """``model name`` from /proc/cpuinfo, plus whether it has native bf16 (AMX / AVX512-BF16)."""
    import platform

    from encoders import cpu_has_bf16

    name = platform.processor() or "unknown CPU"
    try:
        name = next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return f"{name} ({torch.backends.cpu.get_cpu_capability()}, native bf16: {cpu_has_bf16()})"


class _PrepackedLinear(nn.Module):
    """A frozen Linear (+ exact GELU) on torch's private oneDNN kernels, bf16 weights reordered once:
    what ``encoders._bf16.BF16Linear`` did on CPU before it was removed (kept here to re-measure)."""

    def __init__(self, linear: nn.Linear, act: str):
        super().__init__()
        self.out_features, self.act, self.packed = linear.out_features, act, None
        self.weight = linear.weight.detach().to(torch.bfloat16).contiguous()
        self.bias = None if linear.bias is None else linear.bias.detach().to(torch.bfloat16)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        ops = torch.ops.mkldnn
        flat = x.to(torch.bfloat16).reshape(-1, x.shape[-1])  # [N*L, in]
        if self.packed is None:
            self.packed = ops._reorder_linear_weight(self.weight, flat.shape[0])
        y = ops._linear_pointwise(flat, self.packed, self.bias, self.act, [], "none" if self.act == "gelu" else "")
        return y.reshape(*x.shape[:-1], self.out_features)  # [..., out] bf16


def prepack_linears(module: nn.Module) -> nn.Module:
    """Swap every ``nn.Linear`` of a timm ViT for a :class:`_PrepackedLinear`, exact GELU fused into ``fc1``."""
    from timm.layers import Mlp

    for parent in list(module.modules()):
        fuse = type(parent) is Mlp and isinstance(parent.act, nn.GELU) and parent.act.approximate == "none"
        for name, child in list(parent.named_children()):
            if type(child) is nn.Linear:
                setattr(parent, name, _PrepackedLinear(child, "gelu" if fuse and name == "fc1" else "none"))
        if fuse:
            parent.act = nn.Identity()
    return module


def precision_table(labels, batches, repeats):
    """Section 4: img/s of a frozen timm ViT forward, (a) prepacked oneDNN bf16 / (b) autocast / (c) fp32."""
    import copy

    import timm

    arch = {"ViT-S": "vit_small_patch16_224", "ViT-B": "vit_base_patch16_224", "ViT-L": "vit_large_patch16_224"}
    rows = []
    for label in labels:
        model = timm.create_model(arch[label], pretrained=False, num_classes=0).eval().requires_grad_(False)
        packed = prepack_linears(copy.deepcopy(model))
        for bs in batches:
            x = torch.randn(bs, 3, 224, 224)
            packed_fresh = copy.deepcopy(packed)  # packed for this batch's row count on its first call

            def a():
                with torch.no_grad():
                    packed_fresh(x)

            def b():
                with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
                    model(x)

            def c():
                with torch.no_grad():
                    model(x)

            with torch.no_grad():
                ref, out = model(x[:2]), packed_fresh(x[:2]).float()
            err = float((out - ref).norm() / ref.norm())
            r_a, r_b, r_c = _interleaved([a, b, c], bs, repeats)
            rows.append((label, bs, r_a, r_b, r_c, r_a / max(r_b, r_c), err))
            print(f"  {label} bs {bs}: prepacked bf16 {r_a:.2f}, autocast {r_b:.2f}, fp32 {r_c:.2f} img/s",
                  file=sys.stderr)
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.encoders", description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="batch 8 only, no ViT-L, fewer latency frames")
    p.add_argument("--models", default=None, help=f"comma list from {list(MODELS)}")
    p.add_argument("--batches", default="8,32")
    p.add_argument("--repeats", type=int, default=3, help="timed calls per measurement (median)")
    p.add_argument("--frames", type=int, default=100, help="latency samples")
    p.add_argument("--device", default="cpu")
    p.add_argument("--sections", default="1,2,3",
                   help="which tables to run (1 fp32, 2 bf16, 3 latency, 4 precision: private-op bf16 vs public)")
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
    gain = None
    if 4 in sections:
        plabels = [m for m in labels if m.startswith("ViT")]
        peaks = (matmul_peak(torch.float32, args.device), matmul_peak(torch.bfloat16, args.device, repeats=2))
        p_rows = precision_table(plabels, batches, args.repeats)
        print(f"\n4. frozen timm ViT forward on {cpu_model()}; matmul peaks (2048²) fp32 {peaks[0]:.0f}, "
              f"bf16 {peaks[1]:.0f} GFLOP/s; img/s of (a) bf16 prepacked oneDNN Linears, (b) bf16 autocast, (c) fp32")
        print(f"{'model':<6} {'batch':>5} {'(a)':>8} {'(b)':>8} {'(c)':>8} {'(a)/best':>9} {'(a) err':>8}")
        for label, bs, r_a, r_b, r_c, g, err in p_rows:
            print(f"{label:<6} {bs:>5} {r_a:>8.2f} {r_b:>8.2f} {r_c:>8.2f} {g:>8.2f}x {err:>8.4f}")
        gain = (min(r[5] for r in p_rows), max(r[5] for r in p_rows))
        summary.append(f"prepacked bf16 / best public precision {gain[0]:.2f}-{gain[1]:.2f}x (keep only if >= 1.2x)")
    print("\nsummary: " + "; ".join(summary))
    if ratio is not None:
        print(f"ratio (EncoderTransform / bare forward, fp32, worst case): {ratio:.2f}x")
    if gain is not None:
        print(f"ratio (prepacked oneDNN bf16 / better of autocast and fp32, worst-best): {gain[0]:.2f}-{gain[1]:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
