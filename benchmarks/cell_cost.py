"""What one cell of the paper-scale preset costs, from a small cell measured through the real pipeline.

    python -m benchmarks.cell_cost [--device cpu|cuda] [--task reach_block] [--demos 4] [--variations 2]
                                   [--epochs 20] [--e2e-epochs 1]

``recipes.compare +preset=paper`` (recipes/conf/preset/paper.yaml) runs, per task and seed, the paper's
ViT-B contenders (MVP's MAE, CLIP ViT-B/16, supervised ImageNet-1k, a ViT-B from scratch end to end) beside
``oracle_state``, on 80 demos, the 16 test variations, 400 BC epochs for every contender. This benchmark runs
the same contenders (random weights of the same architectures: nothing is downloaded) through the same
``recipes.compare`` at a small size, in a fresh cache, and scales each stage it timed (``results.json``'s
``timings`` and each contender's features / BC seconds) to the preset's size:

* demos and feature caching by demos (80 / ``--demos``: frames per demo are the task's, not the size's);
* BC by demos × epochs (400 / ``--epochs`` frozen, 400 / ``--e2e-epochs`` end to end);
* evaluation by variations (16 / ``--variations``; random policies run every episode to its step limit, so
  this is an upper bound for trained ones).

Prints the machine, the measured and the scaled seconds per stage, the preset's total (6 tasks × 3 seeds), and
last the ratio of the scaled cell to the measured one. On a GPU (``--device cuda``; ``benchmarks.gpu --paper-cell``
runs it) the same scaling gives the cell's cost there.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

ROOT = Path(__file__).resolve().parents[1]
#: the preset's contenders, as random-weight stand-ins of the same architectures
CONTENDERS = ("oracle_state", "mae:random", "clip:random", "imagenet:random", "scratch")
PAPER = {"demos": 80, "variations": 16, "epochs": 400, "cells": 6 * 3}


def measure(args) -> tuple[float, dict, int]:
    """Run the small cell; ``(wall seconds, results.json, training frames)``."""
    with tempfile.TemporaryDirectory(prefix="cell_cost_") as tmp:
        env = {**os.environ, "MVP_TR_HOME": str(Path(tmp) / "home")}
        run = Path(tmp) / "run"
        cmd = [sys.executable, "-m", "recipes.compare", "+preset=paper", f"task={args.task}", "seed=0",
               "encoders=[" + ",".join(CONTENDERS) + "]", f"demos={args.demos}", f"variations={args.variations}",
               f"device={args.device}", f"bc.epochs={args.epochs}", f"bc.warmup_epochs={min(4, args.epochs)}",
               f"bc_end_to_end.epochs={args.e2e_epochs}", "bc_end_to_end.warmup_epochs=0", "progress=false",
               f"hydra.run.dir={run}"]
        t0 = time.perf_counter()
        out = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if out.returncode != 0:
            raise SystemExit(f"recipes.compare failed ({out.returncode}):\n{out.stderr[-3000:]}")
        from mvp_tr.data import EpisodeDataset

        (demos,) = (Path(tmp) / "home" / "demos").iterdir()
        ds = EpisodeDataset(demos)
        frames = sum(ds.episode(i).shape[0] for i in range(len(ds)))
        return wall, json.loads((run / "results.json").read_text()), frames


def scale(res: dict, args, frames: int | None = None) -> list[tuple[str, float, float, int | None]]:
    """``(stage, measured s, scaled s, frame passes measured)`` rows of the small cell and the preset's cell (frame
    passes: the training frames a stage went through, times its epochs; None for demos and evaluation)."""
    per_demo = PAPER["demos"] / args.demos
    rows = [("demos", res["timings"]["demos_s"], res["timings"]["demos_s"] * per_demo, None)]
    for alias, e in res["encoders"].items():
        end_to_end = e.get("trainable", False)
        epochs = args.e2e_epochs if end_to_end else args.epochs
        for key, label, factor, passes in (("features_s", "features", per_demo, 1),
                                           ("bc_s", "BC", per_demo * PAPER["epochs"] / epochs, epochs)):
            if e.get(key) and not (end_to_end and key == "features_s"):  # end to end: no feature cache
                rows.append((f"{alias}: {label}" + (" (end to end)" if end_to_end and key == "bc_s" else ""),
                             e[key], e[key] * factor, None if frames is None else frames * passes))
    t = res["timings"]["evaluate_s"]
    rows.append(("evaluation", t, t * PAPER["variations"] / args.variations, None))
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--task", default="reach_block")
    ap.add_argument("--demos", type=int, default=4)
    ap.add_argument("--variations", type=int, default=2)
    ap.add_argument("--epochs", type=int, default=20)
    ap.add_argument("--e2e-epochs", type=int, default=1)
    args = ap.parse_args(argv)

    import torch

    from benchmarks.encoders import cpu_model, matmul_peak

    device = args.device
    where = (torch.cuda.get_device_name(0) if device.startswith("cuda") else cpu_model())
    peak = matmul_peak(torch.float32, device)
    print(f"device: {where}; {os.cpu_count()} cpus, load {os.getloadavg()[0]:.1f}; fp32 matmul peak {peak:.0f} GFLOP/s")
    print(f"small cell: {args.task}, {args.demos} demos, {args.variations} variations, {args.epochs} BC epochs "
          f"({args.e2e_epochs} end to end), contenders {', '.join(CONTENDERS)}", flush=True)
    wall, res, frames = measure(args)
    rows = scale(res, args, frames)
    print(f"\n{frames} training frames ({frames / args.demos:.0f} a demo); load at the end {os.getloadavg()[0]:.1f}")
    print(f"{'stage':<44} {'measured s':>11} {'ms / frame':>11} {'paper cell s':>13}")
    for stage, measured, scaled, passes in rows:
        per = "" if passes is None else f"{1000 * measured / passes:.2f}"
        print(f"{stage:<44} {measured:>11.1f} {per:>11} {scaled:>13.0f}")
    small, cell = sum(r[1] for r in rows), sum(r[2] for r in rows)
    print(f"{'total (stages)':<44} {small:>11.1f} {'':>11} {cell:>13.0f}")
    print(f"\nmeasured wall {wall:.0f} s; the paper cell: {cell / 3600:.2f} h on this device; the preset's "
          f"{PAPER['cells']} cells (6 tasks x 3 seeds): {cell * PAPER['cells'] / 3600:.1f} h serially")
    print(f"ratio (paper cell / small cell): {cell / small:.0f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
