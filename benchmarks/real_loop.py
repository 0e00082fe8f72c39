"""The real-robot loop's period jitter and policy latency: fake xArm + fake RealSense, frozen ViT-B + MVP controller.

The loop is the deploy loop itself (``mvp_tr.deploy.run_episode``) on ``tasks.real.xarm.make_xarm_env(dry_run=True)``:
the fake SDK (:class:`tasks.real.fakes.FakeXArmAPI`, every guard of the real env on) and a fake RealSense streaming
480 x 640 frames (MVP's crop to 224 px), paced by the env's own ``RateLoop`` at ``--control-dt`` (0.2 s = 5 Hz).
The actor is built the way a deployed policy is (``save_policy`` -> ``find_policies`` -> ``load_actor``): the frozen
``mae_vit_base`` (random weights: the cost does not depend on them; precision ``auto``: bf16 where this CPU has it
natively, :func:`encoders.cpu_has_bf16`, else fp32) + the MVP controller. The actor runs ``--warmup`` times on a
zero observation before the loop (its cold start is excluded, reliability matrix L3). Two rows: the loop with a
zero-cost actor (the fake controller + camera alone), then with the ViT-B policy.

Reported per row: the measured periods (p50 / p99 / max, overruns), the actor's latency per step (p50 / p99; L3:
p99 < 0.5 x period) and the guard events (``stall`` / ``watchdog_hold``: the env held the arm because a step came
late, R10). The ratio, last: p99 period / target period of the ViT-B row (target <= 1.5x; L4's "5 Hz kept at p99"
is a p99 period error < 10 %).

Usage:
    python -m benchmarks.real_loop [--steps 100] [--warmup 5] [--encoder mae_vit_base] [--control-dt 0.2]
                                   [--threads N]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402


class ZeroActor(torch.nn.Module):
    """An actor that costs nothing: the loop's own overhead (SDK calls, camera crop, TensorDicts)."""

    def __init__(self, in_keys):
        super().__init__()
        self.in_keys = list(in_keys)

    def forward(self, td):
        return td.set("action", torch.zeros(8))


def build_actor(encoder: str, folder: Path):
    """A policy saved and loaded as ``recipes.deploy`` loads one; returns ``(actor, its encoder)``."""
    from encoders import Encoder, create_encoder
    from mvp_tr.bc import save_policy
    from mvp_tr.deploy import find_policies, load_actor
    from mvp_tr.policy import ControllerConfig, make_policy

    enc = create_encoder(encoder)  # its name, embed_dim and weights id: load_actor rebuilds it from those
    policy = make_policy(ControllerConfig(feature_dim=enc.embed_dim, normalize_features=False))
    save_policy(folder / "policies" / "bench" / "policy.pt", policy, encoder=enc.name, weights_id=enc.weights_id,
                task="reach_block", robot="xarm7", camera="wrist", image_size=224)
    del enc
    (spec,) = find_policies(folder)
    actor = load_actor(spec)
    return actor, next(m for m in actor.modules() if isinstance(m, Encoder))


def run_row(actor, steps: int, warmup: int, control_dt: float, image_size: int) -> dict:
    from mvp_tr.deploy import run_episode
    from tasks.real.xarm import make_xarm_env

    env = make_xarm_env("reach_block", dry_run=True, image_size=image_size, max_steps=steps, control_dt=control_dt,
                        camera_warmup_s=0.5)
    try:
        zero = env.observation_spec.zero()
        with torch.no_grad():
            for _ in range(warmup):  # cold start outside the loop (run_episode adds one more)
                actor(zero.select(*actor.in_keys))
        t0 = time.perf_counter()
        ep = run_episode(env, actor, max_steps=steps, verbose=False)
        wall = time.perf_counter() - t0
    finally:
        env.close()
    lat = np.asarray(ep.latency_ms)
    counts = ep.guard_counts()
    return {**ep.periods, "lat_p50": float(np.percentile(lat, 50)), "lat_p99": float(np.percentile(lat, 99)),
            "holds": counts.get("stall", 0) + counts.get("watchdog_hold", 0), "guards": counts, "wall_s": wall,
            "steps": ep.steps}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=100, help="control steps per row")
    parser.add_argument("--warmup", type=int, default=5, help="actor calls before the loop (excluded)")
    parser.add_argument("--encoder", default="mae_vit_base", help="registry name (random weights)")
    parser.add_argument("--control-dt", type=float, default=0.2, help="target period, s (0.2 = 5 Hz)")
    parser.add_argument("--image-size", type=int, default=224)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--peak-size", type=int, default=2048, help="side of the matmul whose rate is the peak")
    args = parser.parse_args(argv)
    if args.steps < 2 or args.warmup < 0:
        parser.error("--steps must be >= 2 and --warmup >= 0")
    if args.threads:
        torch.set_num_threads(args.threads)
    import mvp_tr.core  # noqa: F401  (the MUJOCO_GL default before torchrl)
    from benchmarks.encoders import cpu_model, flops_per_image, matmul_peak
    from encoders import cpu_has_bf16
    from mvp_tr.core.keys import STATE, image_key

    n = args.peak_size
    peak32 = matmul_peak(torch.float32, "cpu", n=n)
    peaks = f"fp32 {peak32:.0f}" + (f", bf16 {matmul_peak(torch.bfloat16, 'cpu', n=n):.0f}" if cpu_has_bf16() else "")
    print(f"cpu: {cpu_model()}, {os.cpu_count()} cores, torch threads {torch.get_num_threads()}; "
          f"matmul peak {n}² {peaks} GFLOP/s", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        actor, enc = build_actor(args.encoder, Path(tmp))
    gflop = flops_per_image(enc.backbone, enc.input_size, "cpu") / 1e9
    print(f"policy: {enc.name} ({enc.precision}, {enc.num_parameters() / 1e6:.0f} M params, {gflop:.1f} GFLOP/frame: "
          f">= {gflop / peak32 * 1e3:.0f} ms at the fp32 peak) + MVP controller; {args.steps} steps at "
          f"{1 / args.control_dt:g} Hz, warm-up {args.warmup} calls excluded", flush=True)
    rows = {"fake arm + camera, zero-cost actor": run_row(ZeroActor([image_key(), STATE]), args.steps, 0,
                                                          args.control_dt, args.image_size)}
    rows[f"+ {enc.name} {enc.precision} + controller"] = run_row(actor, args.steps, args.warmup, args.control_dt,
                                                                 args.image_size)
    target = args.control_dt * 1e3
    print(f"\n{'loop':<40} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8} {'overruns':>9} {'policy p50':>11} "
          f"{'policy p99':>11} {'holds':>6}")
    for name, r in rows.items():
        print(f"{name:<40} {r['p50_ms']:>8.1f} {r['p99_ms']:>8.1f} {r['max_ms']:>8.1f} {r['overruns']:>4}/{r['n']:<4} "
              f"{r['lat_p50']:>11.1f} {r['lat_p99']:>11.1f} {r['holds']:>6}")
    vit = rows[f"+ {enc.name} {enc.precision} + controller"]
    verdict = lambda ok: "pass" if ok else "FAIL"  # noqa: E731
    print(f"\npolicy latency p99 {vit['lat_p99']:.1f} ms vs 0.5 x period {0.5 * target:.0f} ms (L3): "
          f"{verdict(vit['lat_p99'] < 0.5 * target)}; p99 period error {100 * (vit['p99_ms'] / target - 1):+.1f}% "
          f"(L4: < 10%): {verdict(vit['p99_ms'] < 1.1 * target)}")
    ratio = vit["p99_ms"] / target
    print(f"p99 period / target period ({target:.0f} ms), {enc.name} policy: {ratio:.2f}x (target <= 1.5x)")
    return {"rows": rows, "ratio": ratio}


if __name__ == "__main__":
    main()
