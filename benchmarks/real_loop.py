"""The real-robot loop's period jitter and policy latency: fake xArm + fake RealSense, frozen ViT + MVP controller.

First, the policy's latency per encoder size and precision on this CPU (the hardware a lab has): for each of
``--sizes`` (default ViT-T, ViT-S, ViT-B at 224 px and the paper's ViT-L at 256 px, random weights: the cost does
not depend on them) the deployed actor (encoder + MVP controller, built as below) is called on rendered sim frames
(``tasks.random_scene_renderer``) in fp32, in bf16 (autocast; where this CPU has no native bf16,
:func:`encoders.cpu_has_bf16`, the row is measured on ``--emulated-steps`` calls only and printed as "not native
here (emulated: N ms)", never as a candidate) and in int8 (:func:`encoders.quant.quantize_int8`: torch's dynamic
quantization of the ViT's Linear layers; kept only if every frame's feature is within cosine ``--min-cosine`` (0.99)
of fp32, measured on ``--frames`` rendered frames and printed; the shipped, trained sim MAE is checked the same
way). Each row: calls measured (``--repeats`` rounds of ``--latency-steps``, fewer where ``--row-budget-s`` runs
out: ViT-L), p50 / p99 latency (medians over the rounds; the quietest round's p99 beside them), GFLOP per frame and
the arithmetic floor at the measured fp32 peak, and the latency bound (p99 < 0.5 x period). The CPU's model and
measured fp32 / bf16 matmul peaks head the table; the setups that keep 5 Hz follow it (by the median p99, then by
the quietest round's: on a shared machine the second is the closer to a robot PC of this kind).

Then the loop itself (``mvp_tr.deploy.loop.run_episode``) on ``tasks.real.xarm.make_xarm_env(dry_run=True)``:
the fake SDK (:class:`tasks.real.fakes.FakeXArmAPI`, every guard of the real env on) and a fake RealSense streaming
480 x 640 frames (MVP's crop to 224 px), paced by the env's own ``RateLoop`` at ``--control-dt`` (0.2 s = 5 Hz).
The actor is built the way a deployed policy is (``save_policy`` -> ``find_policies`` -> ``load_actor``): the frozen
``--encoder`` (default ``mae_vit_base``, random weights; precision ``--loop-precision``, default ``auto``: bf16 where
this CPU has it natively, else fp32; ``int8``: the quantized encoder swapped into the loaded actor) + the MVP
controller. The actor runs ``--warmup`` times on a zero observation before the loop (its cold start is excluded
from the latency bound). Two rows: the loop with a zero-cost actor (the fake controller + camera alone), then with
the ViT policy.

Reported per loop row: the measured periods (p50 / p99 / max, overruns), the actor's latency per step (p50 / p99;
the latency bound: p99 < 0.5 x period) and the guard events (``stall`` / ``watchdog_hold``: the env held the arm
because a step came late). The ratio, last: p99 period / target period of the ViT row (target <= 1.5x; the
period bound, "5 Hz kept at p99", is a p99 period error < 10 %).

On a shared machine the numbers are noisy: the load average is printed before and after.

Usage:
    python -m benchmarks.real_loop [--steps 100] [--warmup 5] [--encoder mae_vit_base] [--control-dt 0.2]
                                   [--loop-precision auto|fp32|bf16|int8] [--threads N]
                                   [--sizes mae_vit_tiny,mae_vit_small,mae_vit_base,mae_vit_large_256]
                                   [--latency-steps 50] [--repeats 3] [--row-budget-s 20] [--frames 8] [--no-table]
    python -m benchmarks.real_loop --quick        # ViT-T at 112 px, 3 loop steps at 20 Hz: seconds
"""

from __future__ import annotations

import argparse
import os
import sys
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
    from mvp_tr.bc.saved import save_policy
    from mvp_tr.deploy.policies import find_policies, load_actor
    from mvp_tr.config import ControllerConfig
    from mvp_tr.policy import make_policy

    enc = create_encoder(encoder)  # its name, embed_dim and weights id: load_actor rebuilds it from those
    policy = make_policy(ControllerConfig(feature_dim=enc.embed_dim, normalize_features=False))
    save_policy(folder / "policies" / "bench", policy, encoder=enc.name, weights_id=enc.weights_id,
                task="reach_block", robot="xarm7", camera="wrist", image_size=224)
    del enc
    (spec,) = find_policies(folder)
    actor = load_actor(spec)
    return actor, next(m for m in actor.modules() if isinstance(m, Encoder))


def run_row(actor, steps: int, warmup: int, control_dt: float, image_size: int) -> dict:
    from mvp_tr.deploy.loop import run_episode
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


PRECISIONS = ("fp32", "bf16", "int8")
QUICK = {"encoder": "mae_vit_tiny_112", "sizes": "mae_vit_tiny_112", "steps": 3, "warmup": 1, "control_dt": 0.05,
         "peak_size": 256, "latency_steps": 3, "emulated_steps": 1, "frames": 2, "repeats": 2}


def encoder_module(actor) -> torch.nn.Module:
    """The TensorDictModule of ``actor`` that wraps its :class:`encoders.Encoder`."""
    from encoders import Encoder

    return next(m for m in actor.modules() if isinstance(getattr(m, "module", None), Encoder))


def variant(name: str, precision: str):
    """``name`` (random weights, seed 0 as ``build_actor`` saves it) at ``precision``: fp32, bf16 or int8."""
    from encoders import create_encoder
    from encoders.quant import quantize_int8

    if precision == "int8":
        return quantize_int8(create_encoder(name, precision="fp32"))
    return create_encoder(name, precision=precision)


def render_frames(n: int, size: int, seed: int = 1) -> torch.Tensor:
    """``n`` rendered sim frames (random table-top scenes around the xArm7) as uint8 ``[n, 3, size, size]``."""
    import tasks

    r = tasks.random_scene_renderer(size, seed)
    try:
        return torch.from_numpy(np.stack([r.frame(i) for i in range(n)])).permute(0, 3, 1, 2).contiguous()
    finally:
        r.close()


def time_actor(actor, obs: list, steps: int, warmup: int, budget_s: float, min_steps: int = 3) -> list[float]:
    """Milliseconds of ``steps`` actor calls, one observation each (cycled), after ``warmup`` calls; stops early
    once ``budget_s`` is spent and at least ``min(min_steps, steps)`` calls are measured."""
    out = []
    with torch.no_grad():
        for i in range(warmup):
            actor(obs[i % len(obs)])
        t_start = time.perf_counter()
        for i in range(steps):
            t0 = time.perf_counter()
            actor(obs[i % len(obs)])
            out.append((time.perf_counter() - t0) * 1e3)
            if len(out) >= min(min_steps, steps) and time.perf_counter() - t_start > budget_s:
                break
    return out


def latency_table(sizes: list[str], *, steps: int, emulated_steps: int, warmup: int, budget_s: float, frames: int,
                  repeats: int, min_cosine: float, peak32: float, period_ms: float, obs_template) -> list[dict]:
    """One row per encoder size and precision (fp32, bf16, int8) of the deployed actor's latency on this CPU.

    Each row is measured ``repeats`` times (rounds of ``steps`` calls, ``budget_s / repeats`` each); its p50 / p99
    are the medians over the rounds (a shared machine's load comes and goes), ``p99_min`` the quietest round's."""
    from benchmarks.encoders import flops_per_image
    from encoders import cpu_has_bf16
    from encoders.quant import feature_cosine, int8_available
    from mvp_tr.core.keys import image_key

    native = cpu_has_bf16()
    rows = []
    for name in sizes:
        with tempfile.TemporaryDirectory() as tmp:
            actor, _ = build_actor(name, Path(tmp))
        slot = encoder_module(actor)
        fp32 = variant(name, "fp32")
        size = fp32.input_size
        gflop = flops_per_image(fp32.backbone, size, "cpu") / 1e9
        imgs = render_frames(max(frames, 1), size)
        obs = [obs_template.clone().set(image_key(), imgs[i].permute(1, 2, 0)) for i in range(imgs.shape[0])]  # the env's HWC
        for prec in PRECISIONS:
            row = {"encoder": name, "precision": prec, "input": size, "gflop": gflop, "params_m":
                   fp32.num_parameters() / 1e6, "floor_ms": gflop / peak32 * 1e3, "native": True, "cosine": None}
            if prec == "int8" and not int8_available():
                rows.append({**row, "status": "skipped", "note": "no int8 engine in this torch"})
                continue
            enc = fp32 if prec == "fp32" else variant(name, prec)
            n, w, reps = steps, warmup, repeats
            if prec == "bf16" and not native:
                row["native"], n, w, reps = False, emulated_steps, min(warmup, 1), 1
            if prec == "int8":
                cos = feature_cosine(fp32, enc, imgs)
                row["cosine"] = {"min": float(cos.min()), "mean": float(cos.mean()), "frames": int(cos.numel())}
            slot.module = enc
            rounds = [np.asarray(time_actor(actor, obs, n, w if k == 0 else 0, budget_s / reps)) for k in range(reps)]
            p99s = [float(np.percentile(lat, 99)) for lat in rounds]
            row.update(n=int(sum(lat.size for lat in rounds)), rounds=reps, p99_rounds=p99s, p99_min=min(p99s),
                       p50=float(np.median([np.percentile(lat, 50) for lat in rounds])), p99=float(np.median(p99s)))
            if not row["native"]:
                row["status"], row["note"] = "emulated", f"not native here (emulated: {row['p50']:.0f} ms)"
            elif row["cosine"] is not None and row["cosine"]["min"] < min_cosine:
                row["status"], row["note"] = "rejected", f"cosine {row['cosine']['min']:.4f} < {min_cosine}"
            else:
                row["status"] = "pass" if row["p99"] < 0.5 * period_ms else "FAIL"
                row["note"] = ""
            rows.append(row)
            print(f"  measured {name} {prec}: p99 per round {' / '.join(f'{x:.1f}' for x in p99s)} ms, "
                  f"{row['n']} calls", flush=True)
            del enc
    return rows


def shipped_cosine(frames: int, min_cosine: float) -> dict | None:
    """The int8 cosine of the shipped, trained sim MAE (``mvp_tr/mae/shipped``), or None when the package has none."""
    from encoders import create_encoder
    from encoders.quant import feature_cosine, int8_available, quantize_int8
    from mvp_tr.mae.sim import SHIPPED_DIR, shipped_record

    rec = shipped_record()
    if rec is None or not int8_available():
        return None
    enc = create_encoder("mae_vit_tiny", weights=SHIPPED_DIR / "mae_sim.safetensors", precision="fp32")
    cos = feature_cosine(enc, quantize_int8(enc), render_frames(max(frames, 1), enc.input_size))
    return {"encoder": f"{enc.name} {enc.input_size} px (shipped sim build {rec['sha256'][:8]})",
            "min": float(cos.min()), "mean": float(cos.mean()), "frames": int(cos.numel()),
            "ok": bool(cos.min() >= min_cosine)}


def print_table(rows: list[dict], period_ms: float) -> None:
    print(f"\n{'encoder':<20} {'px':>4} {'GFLOP':>6} {'floor ms':>9} {'precision':<9} {'calls':>5} {'p50 ms':>8} "
          f"{'p99 ms':>8} {'quietest':>8} {'int8 cos min':>12}  latency (p99 < {0.5 * period_ms:.0f} ms)")
    for r in rows:
        cos = f"{r['cosine']['min']:.4f}" if r["cosine"] else "-"
        if r["status"] == "skipped":
            print(f"{r['encoder']:<20} {r['input']:>4} {r['gflop']:>6.1f} {r['floor_ms']:>9.0f} {r['precision']:<9} "
                  f"{'-':>5} {'-':>8} {'-':>8} {'-':>8} {cos:>12}  {r['note']}")
            continue
        verdict = r["note"] if r["status"] in ("emulated", "rejected") else r["status"]
        print(f"{r['encoder']:<20} {r['input']:>4} {r['gflop']:>6.1f} {r['floor_ms']:>9.0f} {r['precision']:<9} "
              f"{r['n']:>5} {r['p50']:>8.1f} {r['p99']:>8.1f} {r['p99_min']:>8.1f} {cos:>12}  {verdict}")


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true",
                        help="smoke run: " + ", ".join(f"--{k.replace('_', '-')} {v}" for k, v in QUICK.items()))
    parser.add_argument("--steps", type=int, default=100, help="control steps per loop row")
    parser.add_argument("--warmup", type=int, default=5, help="actor calls before the loop / each table row (excluded)")
    parser.add_argument("--encoder", default="mae_vit_base", help="the loop's encoder: registry name (random weights)")
    parser.add_argument("--loop-precision", default="auto", choices=("auto",) + PRECISIONS,
                        help="the loop's encoder precision (auto: bf16 where native, else fp32)")
    parser.add_argument("--control-dt", type=float, default=0.2, help="target period, s (0.2 = 5 Hz)")
    parser.add_argument("--image-size", type=int, default=224)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--peak-size", type=int, default=2048, help="side of the matmul whose rate is the peak "
                        "(an emulated bf16 peak uses at most 512)")
    parser.add_argument("--sizes", default="mae_vit_tiny,mae_vit_small,mae_vit_base,mae_vit_large_256",
                        help="comma-separated encoders of the latency table")
    parser.add_argument("--latency-steps", type=int, default=50, help="actor calls per table row")
    parser.add_argument("--repeats", type=int, default=3, help="rounds per table row (median p50 / p99 reported)")
    parser.add_argument("--emulated-steps", type=int, default=2, help="calls of a row in emulated bf16")
    parser.add_argument("--row-budget-s", type=float, default=20.0,
                        help="a table row stops after this many seconds (at least 3 calls)")
    parser.add_argument("--frames", type=int, default=8, help="rendered frames: the int8 cosine batch and the inputs")
    parser.add_argument("--min-cosine", type=float, default=0.99, help="int8 kept only at this cosine to fp32")
    parser.add_argument("--no-table", action="store_true", help="the loop rows only")
    args = parser.parse_args(argv)
    if args.quick:
        given = {a.split("=", 1)[0] for a in (argv if argv is not None else sys.argv[1:])}
        for k, v in QUICK.items():  # the smoke sizes, unless given explicitly
            if f"--{k.replace('_', '-')}" not in given:
                setattr(args, k, v)
    if args.steps < 2 or args.warmup < 0 or min(args.latency_steps, args.emulated_steps, args.repeats) < 1:
        parser.error("--steps must be >= 2, --warmup >= 0, --latency-steps, --emulated-steps and --repeats >= 1")
    if args.threads:
        torch.set_num_threads(args.threads)
    import mvp_tr.core  # noqa: F401  (the MUJOCO_GL default before torchrl)
    from benchmarks.encoders import cpu_model, flops_per_image, matmul_peak
    from encoders import cpu_has_bf16
    from mvp_tr.core.keys import STATE, image_key
    from tasks.real.xarm import make_xarm_env

    print(f"load average before: {' '.join(f'{x:.2f}' for x in os.getloadavg())}", flush=True)
    n = args.peak_size
    native = cpu_has_bf16()
    peak32 = matmul_peak(torch.float32, "cpu", n=n)
    n16 = n if native else min(n, 512)
    peak16 = matmul_peak(torch.bfloat16, "cpu", n=n16, repeats=5 if native else 2)
    peaks = f"fp32 {peak32:.0f}, bf16 {peak16:.1f}" + ("" if native else f" (emulated, {n16}²)")
    print(f"cpu: {cpu_model()}, {os.cpu_count()} cores, torch threads {torch.get_num_threads()}; "
          f"matmul peak {n}² {peaks} GFLOP/s", flush=True)
    target = args.control_dt * 1e3
    table, shipped = [], None
    if not args.no_table:
        env = make_xarm_env("reach_block", dry_run=True, image_size=args.image_size, max_steps=2,
                            control_dt=args.control_dt, camera_warmup_s=0.0)
        try:
            template = env.observation_spec.zero()
        finally:
            env.close()
        sizes = [s.strip() for s in args.sizes.split(",") if s.strip()]
        print(f"policy latency per encoder and precision ({', '.join(sizes)}; deployed actor = encoder + MVP "
              f"controller, rendered sim frames, {args.warmup} warm-up calls excluded):", flush=True)
        table = latency_table(sizes, steps=args.latency_steps, emulated_steps=args.emulated_steps,
                              warmup=args.warmup, budget_s=args.row_budget_s, frames=args.frames, repeats=args.repeats,
                              min_cosine=args.min_cosine, peak32=peak32, period_ms=target,
                              obs_template=template.select(image_key(), STATE))
        shipped = shipped_cosine(args.frames, args.min_cosine)
        print_table(table, target)
        if shipped:
            print(f"int8 cosine on trained weights, {shipped['encoder']}: min {shipped['min']:.4f}, mean "
                  f"{shipped['mean']:.4f} over {shipped['frames']} frames ({'kept' if shipped['ok'] else 'rejected'})")
        ok = [r for r in table if r["status"] == "pass"]
        keep = ", ".join(f"{r['encoder']} {r['precision']}" for r in ok) or "none"
        quiet = [r for r in table if r["status"] in ("pass", "FAIL") and r["p99_min"] < 0.5 * target]
        quiet = ", ".join(f"{r['encoder']} {r['precision']}" for r in quiet) or "none"
        print(f"keep 5 Hz on this CPU (p99 < half the period): {keep}; in the quietest round: {quiet}; "
              f"bf16 {'native' if native else 'not native here: its rows are emulated, not candidates'}")
    with tempfile.TemporaryDirectory() as tmp:
        actor, enc = build_actor(args.encoder, Path(tmp))
    src = enc  # FLOPs and parameters counted on the float encoder (int8 weights are packed, its ops uncounted)
    if args.loop_precision not in ("auto", enc.precision):
        enc = variant(args.encoder, args.loop_precision)
        encoder_module(actor).module = enc
    gflop = flops_per_image(src.backbone, src.input_size, "cpu") / 1e9
    print(f"\nloop policy: {enc.name} ({enc.precision}, {src.num_parameters() / 1e6:.0f} M params, {gflop:.1f} "
          f"GFLOP/frame: >= {gflop / peak32 * 1e3:.0f} ms at the fp32 peak) + MVP controller; {args.steps} steps at "
          f"{1 / args.control_dt:g} Hz, warm-up {args.warmup} calls excluded", flush=True)
    rows = {"fake arm + camera, zero-cost actor": run_row(ZeroActor([image_key(), STATE]), args.steps, 0,
                                                          args.control_dt, args.image_size)}
    rows[f"+ {enc.name} {enc.precision} + controller"] = run_row(actor, args.steps, args.warmup, args.control_dt,
                                                                 args.image_size)
    print(f"\n{'loop':<40} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8} {'overruns':>9} {'policy p50':>11} "
          f"{'policy p99':>11} {'holds':>6}")
    for name, r in rows.items():
        print(f"{name:<40} {r['p50_ms']:>8.1f} {r['p99_ms']:>8.1f} {r['max_ms']:>8.1f} {r['overruns']:>4}/{r['n']:<4} "
              f"{r['lat_p50']:>11.1f} {r['lat_p99']:>11.1f} {r['holds']:>6}")
    vit = rows[f"+ {enc.name} {enc.precision} + controller"]
    verdict = lambda ok: "pass" if ok else "FAIL"  # noqa: E731
    print(f"\npolicy latency p99 {vit['lat_p99']:.1f} ms vs 0.5 x period {0.5 * target:.0f} ms (the latency bound): "
          f"{verdict(vit['lat_p99'] < 0.5 * target)}; p99 period error {100 * (vit['p99_ms'] / target - 1):+.1f}% "
          f"(the period bound: < 10%): {verdict(vit['p99_ms'] < 1.1 * target)}")
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    ratio = vit["p99_ms"] / target
    print(f"p99 period / target period ({target:.0f} ms), {enc.name} policy: {ratio:.2f}x (target <= 1.5x)")
    return {"rows": rows, "ratio": ratio, "table": table, "shipped_cosine": shipped, "peaks": {"fp32": peak32,
            "bf16": peak16, "bf16_native": native}}


if __name__ == "__main__":
    main()
