"""The prepared accelerator run: ``python -m benchmarks.gpu [--smoke] [--device cuda]``.

One script for a session that is lent a GPU, sized to finish in
a few minutes of device time:

1. the card (name, memory, compute capability) and its measured bf16 matmul peak (8192² ``mm``);
2. MAE pre-training throughput, the engine's GPU settings (bf16 autocast, timm's fused
   ``scaled_dot_product_attention``, fused AdamW): img/s of forward + backward + step for ViT-B
   (and ViT-S, ViT-L) with the 512 × 8 decoder at 224 px, mask 0.75, and the model-FLOP
   utilisation (FLOPs of the step from ``torch.utils.flop_counter`` × img/s over the measured peak);
3. frozen-encoder inference: the paper's ViT-L at 256 px (``mae_vit_large_256``) and ViT-B through
   ``EncoderTransform`` (uint8 frames in, bf16) vs bare timm under bf16 autocast on preprocessed
   tensors, img/s and achieved TFLOP/s;
4. ``recipes.compare`` end to end on the device at a reduced size (ReachBlock, 8 demos, 4
   variations, a frozen random ViT-S and the scratch ConvNet, 100 + 10 BC epochs; demos collected
   into a temporary folder): its wall time and the share of each step (demos, train, evaluate).

5. with ``--paper-cell``, one cell of the paper-scale preset (``recipes.compare +preset=paper``) measured at a
   small size and scaled to its full size (:mod:`benchmarks.cell_cost`).

``--smoke`` shrinks every size (ViT-tiny MAE at 64 px, ViT-S encoder, tiny batches) so the whole
path runs on a CPU in seconds; ``tests/benchmarks/test_gpu_smoke.py`` runs it that way. The MFU of the
ViT-B MAE row is printed last.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import torch

os.environ.setdefault("HF_HUB_OFFLINE", "1")


def card(device: torch.device) -> str:
    """One line naming the device."""
    if device.type != "cuda":
        return f"{device} (no accelerator), torch {torch.__version__}, {torch.get_num_threads()} threads"
    p = torch.cuda.get_device_properties(device)
    return (f"{p.name}, {p.total_memory / 2**30:.0f} GiB, compute capability {p.major}.{p.minor}, "
            f"torch {torch.__version__}, CUDA {torch.version.cuda}")


def mae_row(arch: str, img: int, batch: int, steps: int, device: torch.device, decoder=(512, 8, 16)) -> dict:
    """img/s, GFLOP per image and peak memory of MAE training steps with the engine's GPU settings."""
    from torch.utils.flop_counter import FlopCounterMode

    from benchmarks.encoders import sync_device
    from benchmarks.mae import build_model, train_step

    model, opt = build_model(arch, img, decoder, way="ours", attention="sdpa", device=str(device))
    x = torch.randn(batch, 3, img, img, device=device)
    with FlopCounterMode(display=False) as fc:
        train_step(model, opt, x, True)  # also the first warm-up
    for _ in range(2):
        train_step(model, opt, x, True)
    sync_device(str(device))
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    t = time.perf_counter()
    for _ in range(steps):
        train_step(model, opt, x, True)
    sync_device(str(device))
    dt = (time.perf_counter() - t) / steps
    mem = torch.cuda.max_memory_allocated(device) / 2**30 if device.type == "cuda" else float("nan")
    return {"arch": arch, "img": img, "batch": batch, "ips": batch / dt,
            "gflop_per_img": fc.get_total_flops() / 1e9 / batch, "mem_gib": mem}


def encoder_row(name: str, timm_name: str, img: int, batch: int, repeats: int, device: torch.device) -> dict:
    """Frozen encoder (bf16 through ``EncoderTransform``, uint8 in) vs bare timm under bf16 autocast."""
    import timm

    from benchmarks.encoders import paired_timing, frames_td, transform_call, autocast_call, flops_per_image
    from encoders import EncoderTransform, create_encoder

    enc = create_encoder(name, precision="bf16").to(device)
    transform = EncoderTransform(enc)
    bare = timm.create_model(timm_name, pretrained=False, num_classes=0, img_size=img).eval().to(device)
    frames = torch.randint(0, 256, (batch, 3, img, img), dtype=torch.uint8, device=device)
    r_ours, r_timm = paired_timing(transform_call(transform, frames_td(frames), device.type),
                             autocast_call(bare, enc.preprocess(frames), device.type), batch, repeats)
    gflop = flops_per_image(bare, img, device.type) / 1e9
    return {"name": name, "img": img, "batch": batch, "ours": r_ours, "timm": r_timm, "gflop_per_img": gflop}


def compare_row(device: torch.device, smoke: bool) -> dict:
    """``mvp_tr.study.compare.run_compare`` end to end on ``device`` at a reduced size; its timings."""
    import tempfile

    from mvp_tr.study.compare import run_compare

    size = dict(demos=1, variations=1, image_size=64, encoders=["mae_vit_tiny:random", "scratch_convnet"],
                bc={"epochs": 2, "warmup_epochs": 0}, bc_end_to_end={"epochs": 1, "warmup_epochs": 0}) if smoke else \
        dict(demos=8, variations=4, image_size=224, encoders=["mae_vit_small:random", "scratch_convnet"],
             bc={"epochs": 100}, bc_end_to_end={"epochs": 10})
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        res = run_compare(task="reach_block", seed=0, camera="wrist", run_dir=f"{tmp}/run", data_root=tmp,
                          progress=False, device=str(device), echo=lambda *_: None, **size)
        wall = time.perf_counter() - t
    return {"wall_s": wall, **res["timings"], "size": size, "device": res["device"]}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.gpu", description=__doc__.split("\n")[0])
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--smoke", action="store_true", help="tiny sizes: checks the whole path on a CPU in seconds")
    p.add_argument("--steps", type=int, default=10, help="timed MAE steps per row")
    p.add_argument("--repeats", type=int, default=10, help="timed encoder calls per row (median)")
    p.add_argument("--paper-cell", action="store_true",
                   help="then one cell of the paper preset (+preset=paper) at a small size, scaled to its full size "
                        "(python -m benchmarks.cell_cost --device <device>)")
    args = p.parse_args(argv)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        p.error("--device cuda: no CUDA device here (use --device cpu --smoke to check the script)")
    if args.smoke:
        mae = [("vit_tiny", 64, 4)]
        enc = [("mae_vit_small", "vit_small_patch16_224", 224, 2)]
        steps, repeats, n = 1, 1, 512
    else:  # ViT-B first: the row the issue asks for
        mae = [("vit_base", 224, 128), ("vit_small", 224, 256), ("vit_large", 224, 64)]
        enc = [("mae_vit_large_256", "vit_large_patch16_224", 256, 64), ("mae_vit_base", "vit_base_patch16_224", 224, 128)]
        steps, repeats, n = args.steps, args.repeats, 8192
    print(f"device: {card(device)}", flush=True)
    from benchmarks.encoders import matmul_peak

    peak = matmul_peak(torch.bfloat16, device.type, n=n, repeats=10)
    print(f"bf16 matmul peak, {n}² mm: {peak / 1e3:.1f} TFLOP/s", flush=True)

    rows = []
    for arch, img, batch in mae:
        r = mae_row(arch, img, batch, steps, device)
        r["mfu"] = r["gflop_per_img"] * r["ips"] / peak
        rows.append(r)
        print(f"  MAE {arch} {img}px batch {batch}: {r['ips']:.1f} img/s, MFU {r['mfu']:.0%}", flush=True)
    erows = [encoder_row(name, tname, img, batch, repeats, device) for name, tname, img, batch in enc]

    print("\nMAE pre-training, bf16 autocast + fused SDPA + fused AdamW, 512x8 decoder, mask 0.75 (fwd + bwd + step)")
    print(f"{'encoder':<10}{'px':>5}{'batch':>7}{'img/s':>9}{'GFLOP/img':>11}{'TFLOP/s':>9}{'MFU':>6}{'peak mem':>10}")
    for r in rows:
        print(f"{r['arch']:<10}{r['img']:>5}{r['batch']:>7}{r['ips']:>9.1f}{r['gflop_per_img']:>11.1f}"
              f"{r['gflop_per_img'] * r['ips'] / 1e3:>9.1f}{r['mfu']:>6.0%}{r['mem_gib']:>8.1f} GiB")
    print("\nFrozen encoders, bf16: EncoderTransform on uint8 frames vs bare timm under bf16 autocast on preprocessed input")
    print(f"{'encoder':<20}{'px':>5}{'batch':>7}{'ours img/s':>12}{'timm img/s':>12}{'ratio':>7}{'TFLOP/s':>9}")
    for r in erows:
        print(f"{r['name']:<20}{r['img']:>5}{r['batch']:>7}{r['ours']:>12.1f}{r['timm']:>12.1f}"
              f"{r['ours'] / r['timm']:>6.2f}x{r['gflop_per_img'] * r['ours'] / 1e3:>9.2f}")
    c = compare_row(device, args.smoke)
    print(f"\nrecipes.compare end to end on {c['device']} (reach_block, {c['size']['demos']} demos, "
          f"{c['size']['variations']} variations, {' + '.join(c['size']['encoders'])}):")
    print(f"  total {c['wall_s']:.1f} s: demos {c['demos_s']} s, train {c['train_s']} s, evaluate {c['evaluate_s']} s")
    if args.paper_cell:
        from benchmarks import cell_cost

        print("\nOne cell of the paper preset (benchmarks.cell_cost):", flush=True)
        cell_cost.main(["--device", str(device)])
    first = rows[0]
    print(f"\nMFU of MAE {first['arch']} bf16 on {card(device).split(',')[0]}: {first['mfu']:.1%} "
          f"({first['ips']:.1f} img/s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
