"""MAE pre-training throughput: ``python -m benchmarks.mae [--quick]``.

Measures, in one run on this machine:

* the matmul peaks (2048² ``mm``, fp32 and bf16) the achieved rates are compared with;
* img/s of one training step (forward + backward + fused AdamW step) for ViT-tiny and ViT-S
  MAE (512-d × 8 decoder, 224 px, batch 32, mask 0.75) in fp32 and bf16 autocast, with the
  engine's CPU attention (``math``) and with fused SDPA, and the GFLOP/s that implies (FLOPs
  counted by ``torch.utils.flop_counter`` on the same step);
* DDP scaling on CPU: 2 gloo processes × 1 thread vs 1 process × 1 thread (embedded model).

The ratios come last: bf16 ViT-S img/s over the MAE repository's ~11 img/s on this kind of
machine (target ≥ 1.5), and the DDP scaling (target ≥ 1.6).
"""

from __future__ import annotations

import argparse
import os
import socket
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as recipes.pretrain sets it (see there)

import torch  # noqa: E402

REF_BF16 = {"vit_small": 11.0, "vit_tiny": 11.6}  # MAE repo on this machine kind (issue 5)
REF_FP32 = {"vit_small": 4.8, "vit_tiny": 5.4}


def _model(arch: str, img: int, decoder=(512, 8, 16), attention: str = "math"):
    from mvp_tr.mae.model import MAEConfig, MaskedAutoencoder, set_attention
    from mvp_tr.mae.engine import param_groups

    torch.manual_seed(0)
    d, depth, heads = decoder
    m = MaskedAutoencoder(MAEConfig(arch=arch, img_size=img, decoder_embed_dim=d, decoder_depth=depth,
                                    decoder_num_heads=heads))
    set_attention(m, attention)
    opt = torch.optim.AdamW(param_groups(m, 0.05), lr=1e-4, betas=(0.9, 0.95), fused=True)
    return m, opt


def _step(net, opt, x, bf16: bool) -> float:
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        loss, _, _ = net(x)
    loss.backward()
    opt.step()
    opt.zero_grad(set_to_none=True)
    return float(loss.detach())


def train_rate(arch: str, bf16: bool, attention: str, batch: int, steps: int) -> tuple[float, float]:
    """(img/s, GFLOP per step) of fwd + bwd + AdamW step at 224 px."""
    from torch.utils.flop_counter import FlopCounterMode

    m, opt = _model(arch, 224, attention=attention)
    x = torch.randn(batch, 3, 224, 224)
    with FlopCounterMode(display=False) as fc:
        _step(m, opt, x, bf16)  # also the warm-up
    t = time.perf_counter()
    for _ in range(steps):
        _step(m, opt, x, bf16)
    dt = (time.perf_counter() - t) / steps
    return batch / dt, fc.get_total_flops() / 1e9


def _ddp_worker(rank: int, world: int, port: int, steps: int, batch: int, out):
    torch.set_num_threads(1)
    if world > 1:
        import torch.distributed as dist
        from torch.nn.parallel import DistributedDataParallel as DDP

        os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
        dist.init_process_group("gloo", rank=rank, world_size=world)
    from mvp_tr.mae.engine import embedded_model_config

    c = embedded_model_config()
    m, opt = _model(c.arch, c.img_size, (c.decoder_embed_dim, c.decoder_depth, c.decoder_num_heads))
    net = DDP(m) if world > 1 else m
    x = torch.randn(batch, 3, c.img_size, c.img_size)
    for _ in range(2):
        _step(net, opt, x, True)
    if world > 1:
        dist.barrier()
    t = time.perf_counter()
    for _ in range(steps):
        _step(net, opt, x, True)
    dt = time.perf_counter() - t
    if rank == 0:
        out.put(world * batch * steps / dt)
    if world > 1:
        dist.destroy_process_group()


def ddp_rate(world: int, steps: int, batch: int) -> float:
    import torch.multiprocessing as mp

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ctx = mp.get_context("spawn")
    q = ctx.SimpleQueue()
    mp.start_processes(_ddp_worker, args=(world, port, steps, batch, q), nprocs=world, start_method="spawn")
    return q.get()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="1 timed step per row, fewer DDP steps")
    args = ap.parse_args()
    steps = 1 if args.quick else 2
    from benchmarks.encoders import matmul_peak

    peak32, peak16 = matmul_peak(torch.float32, "cpu", repeats=10), matmul_peak(torch.bfloat16, "cpu", repeats=10)
    print(f"threads {torch.get_num_threads()}, matmul peak 2048²: fp32 {peak32:.0f} GFLOP/s, bf16 {peak16:.0f} GFLOP/s")
    rows, best = [], {}
    for arch in ("vit_tiny", "vit_small"):
        for mode, attention in (("fp32", "math"), ("bf16", "sdpa"), ("bf16", "math")):
            ips, gflop = train_rate(arch, mode == "bf16", attention, 32, steps)
            peak = peak16 if mode == "bf16" else peak32
            achieved = gflop * ips / 32
            ref = (REF_BF16 if mode == "bf16" else REF_FP32)[arch]
            rows.append((arch, mode, attention, ips, ref, gflop / 32, achieved, 100 * achieved / peak))
            if mode == "bf16" and attention == "math":
                best[arch] = ips  # what the engine runs on CPU (attention=auto)
            print(f"  measured {arch} {mode} {attention}: {ips:.1f} img/s", flush=True)
    one = ddp_rate(1, 3 if args.quick else 6, 32)
    two = ddp_rate(2, 3 if args.quick else 6, 32)
    print()
    print(f"{'model (512x8 dec, 224px, bs32)':<32}{'amp':<6}{'attn':<6}{'img/s':>8}{'MAE repo':>10}"
          f"{'GFLOP/img':>11}{'GFLOP/s':>9}{'% peak':>8}")
    for arch, mode, att, ips, ref, gpi, ach, pct in rows:
        print(f"{arch:<32}{mode:<6}{att:<6}{ips:>8.1f}{ref:>10.1f}{gpi:>11.1f}{ach:>9.0f}{pct:>7.0f}%")
    print(f"{'DDP embedded (tiny/112, bs32/proc)':<32}{'bf16':<6}{'math':<6}  1 proc x 1 thread {one:.1f} img/s, "
          f"2 procs x 1 thread {two:.1f} img/s")
    print(f"ratio ViT-tiny bf16 (engine default) / MAE repo: {best['vit_tiny'] / REF_BF16['vit_tiny']:.2f}x")
    print(f"ratio DDP 2x1 / 1x1: {two / one:.2f}x (target >= 1.6)")
    print(f"ratio ViT-S bf16 (engine default) / MAE repo 11 img/s: {best['vit_small'] / REF_BF16['vit_small']:.2f}x "
          "(target >= 1.5)")


if __name__ == "__main__":
    main()
