"""MAE pre-training throughput: ``python -m benchmarks.mae [--quick]``.

Measures, in one run on this machine:

* the matmul peaks (2048² ``mm``, fp32 and bf16) the achieved rates are compared with;
* img/s of one training step (forward + backward + AdamW step) for ViT-tiny and ViT-S MAE
  (512-d × 8 decoder, 224 px, batch 32, mask 0.75) in fp32 and bf16 autocast, two ways on the same
  model: **ours** (the engine's CPU settings: glibc keeping freed memory, fused AdamW, timm's
  explicit-matmul attention) and **MAE repo** (how the MAE repository runs it: the same timm blocks
  and explicit attention, ``torch.optim.AdamW`` with its CPU default for-loop implementation, glibc's
  allocator as it comes). Each row runs in its own fresh process, so neither inherits the other's
  allocator state; both keep libgomp's default OpenMP waiting unless the caller exported one. The
  GFLOP/s come from ``torch.utils.flop_counter`` on the same step;
* DDP scaling on CPU: 2 gloo processes × 1 thread vs 1 process × 1 thread (the sim MAE model at its
  recipe's batch of 128 per process), in bf16 (the recipe's amp here) and fp32, beside what two
  concurrent single-thread 1024² matmul processes get over one in each dtype (the cores' own
  scaling, with no all-reduce).

Each row is measured ``--repeats`` times, ours and the MAE-repo way alternating; the best is kept.

The ratios come last: ours over the MAE-repo way on ViT-S bf16 in this run (target ≥ 1.5), the
same over the issue's fixed ~11 img/s (measured on an idle machine of this kind), and the DDP
scaling (target ≥ 1.6).
"""

from __future__ import annotations

import argparse
import os
import socket
import time

import torch

from benchmarks import in_fresh_process

REF_BF16 = {"vit_small": 11.0, "vit_tiny": 11.6}  # MAE repo on an idle machine of this kind
REF_FP32 = {"vit_small": 4.8, "vit_tiny": 5.4}
WAYS = ("mae_repo", "ours")


def build_model(arch: str, img: int, decoder=(512, 8, 16), way: str = "ours", attention: str = "math",
           device: str = "cpu"):
    """A seeded MAE on ``device`` and its AdamW, set up the way ``way`` runs it (see the module
    docstring); ``attention="sdpa"`` is the engine's choice off CPU."""
    from mvp_tr.optim import param_groups
    from mvp_tr.mae.model import MAEConfig, MaskedAutoencoder, set_attention

    if way == "ours":
        from mvp_tr.core.runtime import keep_freed_memory

        keep_freed_memory()
    torch.manual_seed(0)
    d, depth, heads = decoder
    m = MaskedAutoencoder(MAEConfig(arch=arch, img_size=img, decoder_embed_dim=d, decoder_depth=depth,
                                    decoder_num_heads=heads)).to(device)
    set_attention(m, attention)  # math: the engine's CPU choice (attention=auto); the MAE repo's timm 0.3.2 Block
    impl = dict(fused=True) if way == "ours" else dict(foreach=False)  # torch's CPU default: a for-loop
    opt = torch.optim.AdamW(param_groups(m, 0.05), lr=1e-4, betas=(0.9, 0.95), **impl)
    return m, opt


def train_step(net, opt, x, bf16: bool) -> None:
    """One forward + backward + AdamW step on ``x``'s device (no host sync: callers time whole loops)."""
    with torch.autocast(x.device.type, dtype=torch.bfloat16, enabled=bf16):
        loss, _, _ = net(x)
    loss.backward()
    opt.step()
    opt.zero_grad(set_to_none=True)


def _rate_worker(way: str, arch: str, bf16: bool, batch: int, steps: int, out) -> None:
    from torch.utils.flop_counter import FlopCounterMode

    m, opt = build_model(arch, 224, way=way)
    x = torch.randn(batch, 3, 224, 224)
    with FlopCounterMode(display=False) as fc:
        train_step(m, opt, x, bf16)  # also the warm-up
    train_step(m, opt, x, bf16)
    t = time.perf_counter()
    for _ in range(steps):
        train_step(m, opt, x, bf16)
    dt = (time.perf_counter() - t) / steps
    out.put((batch / dt, fc.get_total_flops() / 1e9))


def train_rate(way: str, arch: str, bf16: bool, batch: int = 32, steps: int = 2) -> tuple[float, float]:
    """(img/s, GFLOP per step) of fwd + bwd + AdamW step at 224 px, in a fresh process."""
    return in_fresh_process(_rate_worker, way, arch, bf16, batch, steps)


def _ddp_worker(rank: int, world: int, port: int, steps: int, batch: int, bf16: bool, out):
    torch.set_num_threads(1)
    if world > 1:
        import torch.distributed as dist
        from torch.nn.parallel import DistributedDataParallel as DDP

        os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
        dist.init_process_group("gloo", rank=rank, world_size=world)
    from mvp_tr.mae.config import mae_sim_model_config

    c = mae_sim_model_config()
    m, opt = build_model(c.arch, c.img_size, (c.decoder_embed_dim, c.decoder_depth, c.decoder_num_heads))
    net = DDP(m) if world > 1 else m
    x = torch.randn(batch, 3, c.img_size, c.img_size)
    for _ in range(2):
        train_step(net, opt, x, bf16)
    if world > 1:
        dist.barrier()
    t = time.perf_counter()
    for _ in range(steps):
        train_step(net, opt, x, bf16)
    dt = time.perf_counter() - t
    if rank == 0:
        out.put(world * batch * steps / dt)
    if world > 1:
        dist.destroy_process_group()


def ddp_rate(world: int, steps: int, batch: int, bf16: bool = True) -> float:
    """img/s of ``world`` gloo DDP processes x 1 thread training the sim MAE (fwd + bwd + step)."""
    import torch.multiprocessing as mp

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ctx = mp.get_context("spawn")
    q = ctx.SimpleQueue()
    mp.start_processes(_ddp_worker, args=(world, port, steps, batch, bf16, q), nprocs=world, start_method="spawn")
    return q.get()


def _mm_worker(rank: int, dtype: str, seconds: float, barrier, out):
    torch.set_num_threads(1)
    a = torch.randn(1024, 1024, dtype=getattr(torch, dtype))
    a @ a
    barrier.wait()
    n, t = 0, time.perf_counter()
    while time.perf_counter() - t < seconds:
        a @ a
        n += 1
    out.put(n)


def matmul_scaling(dtype: str, seconds: float = 3.0) -> float:
    """Total 1024² matmuls of 2 concurrent single-thread processes over those of 1: what the machine's
    cores give two DDP ranks doing that work (an all-reduce-free ceiling for the DDP ratio)."""
    import torch.multiprocessing as mp

    ctx = mp.get_context("spawn")
    counts = []
    for world in (1, 2):
        q, barrier = ctx.SimpleQueue(), ctx.Barrier(world)
        mp.start_processes(_mm_worker, args=(dtype, seconds, barrier, q), nprocs=world, start_method="spawn")
        counts.append(sum(q.get() for _ in range(world)))
    return counts[1] / counts[0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="1 timed step per row, fewer DDP steps")
    ap.add_argument("--repeats", type=int, default=2, help="alternating measurements per row (best kept)")
    ap.add_argument("--sections", default="train,ddp", help="train (ours vs the MAE-repo way), ddp, or both")
    args = ap.parse_args()
    if args.repeats < 1:
        ap.error("--repeats must be >= 1")
    sections = {x.strip() for x in args.sections.split(",")}
    if not sections or sections - {"train", "ddp"}:
        ap.error(f"--sections {args.sections!r}: choose from train, ddp")
    steps = 1 if args.quick else 2
    from benchmarks.encoders import matmul_peak

    def peaks():
        return matmul_peak(torch.float32, "cpu", repeats=10), matmul_peak(torch.bfloat16, "cpu", repeats=10)

    peak32, peak16 = peaks()
    print(f"threads {torch.get_num_threads()}, OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', '(libgomp default)')}, "
          f"matmul peak 2048² at the start: fp32 {peak32:.0f} GFLOP/s, bf16 {peak16:.0f} GFLOP/s", flush=True)
    if os.environ.get("MVP_TR_KEEP_FREED_MEMORY") == "0":
        print("note: MVP_TR_KEEP_FREED_MEMORY=0 is exported, so 'ours' runs with glibc's allocator as it comes")
    rows, got = [], {}
    for arch in ("vit_tiny", "vit_small") if "train" in sections else ():
        for mode in ("fp32", "bf16"):
            best = {}
            for _ in range(args.repeats):  # the two ways alternate, so they see the same machine; best kept
                for way in WAYS:
                    ips, gflop = train_rate(way, arch, mode == "bf16", 32, steps)
                    if ips > best.get(way, (0.0,))[0]:
                        best[way] = (ips, gflop)
                    print(f"  measured {arch} {mode} {way}: {ips:.1f} img/s", flush=True)
            for way in WAYS:
                ips, gflop = best[way]
                achieved = gflop * ips / 32
                got[arch, mode, way] = ips
                rows.append((arch, mode, way, ips, gflop / 32, achieved))
    ddp_batch = 128  # the sim recipe's batch per process (recipes/conf/pretrain/data/sim.yaml)
    ddp, mm_scale = {}, {}
    for mode in ("bf16", "fp32") if "ddp" in sections else ():  # the recipe's amp here, and fp32
        for world in (1, 2):
            ddp[mode, world] = ddp_rate(world, 2 if args.quick else 4, ddp_batch, mode == "bf16")
        mm_scale[mode] = matmul_scaling({"bf16": "bfloat16", "fp32": "float32"}[mode])
        print(f"  measured DDP {mode}: {ddp[mode, 1]:.1f} -> {ddp[mode, 2]:.1f} img/s; two single-thread "
              f"matmul processes {mm_scale[mode]:.2f}x one", flush=True)
    end32, end16 = peaks()  # other jobs move the peak during the run: the best of start and end is the yardstick
    peak32, peak16 = max(peak32, end32), max(peak16, end16)
    print()
    print(f"matmul peak 2048² (best of start and end): fp32 {peak32:.0f} GFLOP/s, bf16 {peak16:.0f} GFLOP/s")
    if rows:
        print(f"{'model (512x8 dec, 224px, bs32)':<32}{'amp':<6}{'way':<10}{'img/s':>8}{'issue fig.':>11}"
              f"{'GFLOP/img':>11}{'GFLOP/s':>9}{'% peak':>8}")
    for arch, mode, way, ips, gpi, ach in rows:
        pct = 100 * ach / (peak16 if mode == "bf16" else peak32)
        fig = (REF_BF16 if mode == "bf16" else REF_FP32)[arch]
        print(f"{arch:<32}{mode:<6}{way:<10}{ips:>8.1f}{fig:>11.1f}{gpi:>11.1f}{ach:>9.0f}{pct:>7.0f}%")
    if ddp:
        print(f"\nDDP, sim MAE model (tiny/112, batch {ddp_batch} per process), gloo, 1 thread per process; "
              "'1024² mm 2 vs 1': two concurrent single-thread matmul processes over one (no all-reduce)")
        print(f"{'amp':<6}{'1 proc img/s':>14}{'2 procs img/s':>15}{'2 vs 1':>8}{'1024² mm 2 vs 1':>17}")
        for mode in ("bf16", "fp32"):
            print(f"{mode:<6}{ddp[mode, 1]:>14.1f}{ddp[mode, 2]:>15.1f}{ddp[mode, 2] / ddp[mode, 1]:>7.2f}x"
                  f"{mm_scale[mode]:>16.2f}x")
    if rows:
        for arch in ("vit_tiny", "vit_small"):
            print(f"ratio {arch} fp32 ours / MAE-repo way (same run): "
                  f"{got[arch, 'fp32', 'ours'] / got[arch, 'fp32', 'mae_repo']:.2f}x")
        print(f"ratio ViT-tiny bf16 ours / MAE-repo way (same run): "
              f"{got['vit_tiny', 'bf16', 'ours'] / got['vit_tiny', 'bf16', 'mae_repo']:.2f}x")
        print(f"ratio ViT-S bf16 ours / the issue's fixed 11 img/s (idle machine): "
              f"{got['vit_small', 'bf16', 'ours'] / REF_BF16['vit_small']:.2f}x")
    if ddp:
        print(f"ratio DDP 2x1 / 1x1, fp32: {ddp['fp32', 2] / ddp['fp32', 1]:.2f}x (the cores' fp32 matmul scaling "
              f"{mm_scale['fp32']:.2f}x)")
        print(f"ratio DDP 2x1 / 1x1, bf16 (the recipe's amp): {ddp['bf16', 2] / ddp['bf16', 1]:.2f}x (target >= 1.6; "
              f"the cores' bf16 matmul scaling {mm_scale['bf16']:.2f}x)")
    if rows:
        print(f"ratio ViT-S bf16 ours / MAE-repo way (same run): "
              f"{got['vit_small', 'bf16', 'ours'] / got['vit_small', 'bf16', 'mae_repo']:.2f}x (target >= 1.5)")

if __name__ == "__main__":
    main()
