"""The first run, the way a new user meets it: ``python -m benchmarks.first_run [--clone] [--build] [--under-load]``.

Runs README command 1's job, ``python -m recipes.compare`` with no arguments, in a fresh process
with an empty cache (a new ``$MVP_TR_HOME``), and prints:

* the CPU model and this run's measured matmul peaks (2048² ``mm``, fp32 and bf16);
* each stage's wall time and share of the total: the install (``--clone``: a ``git clone`` of this
  checkout, a new venv and ``pip install -e . -c constraints.txt``, as command 1 does), the
  process start, the demos, each contender's encoder (the sim MAE: the shipped build
  installed, or with ``--build`` built here), feature caching and BC, the evaluation;
* with ``--build``, the sim MAE build's throughput (images per second over its schedule,
  rendering included) and the same as a fraction of the measured peak of its precision
  (GFLOP per image from ``torch.utils.flop_counter`` on one training step);
* with ``--under-load``, the same run again beside one other 2-thread job (a matmul loop), and each
  stage's speed as a fraction of its idle speed (a fair share of 2 cores is 50 %; target >= 40 %).

The ratio last: the total over the ten-minute budget (target <= 1.0).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BUDGET_S = 600.0


def _burn(stop, threads: int = 2) -> None:
    """The other job: a 2-thread fp32 matmul loop until ``stop`` is set."""
    import torch

    torch.set_num_threads(threads)
    a = torch.randn(1024, 1024)
    while not stop.is_set():
        a @ a


def _compare(python: str, cwd: Path, home: Path, run_dir: Path, build: bool) -> tuple[float, dict]:
    env = {**os.environ, "MVP_TR_HOME": str(home), "MUJOCO_GL": "egl", "HF_HUB_OFFLINE": "1"}
    if build:
        env["MVP_TR_BUILD_MAE_SIM"] = "1"
    else:
        env.pop("MVP_TR_BUILD_MAE_SIM", None)
    t0 = time.perf_counter()
    out = subprocess.run([python, "-m", "recipes.compare", "progress=false", f"hydra.run.dir={run_dir}"], cwd=cwd,
                         env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if out.returncode != 0:
        raise SystemExit(f"recipes.compare failed ({out.returncode}):\n{out.stderr[-3000:]}")
    return wall, json.loads((run_dir / "results.json").read_text())


def stages(wall: float, res: dict) -> dict[str, float]:
    """Stage -> seconds of one compare run (its ``timings`` and each contender's encoder / features / BC)."""
    t = res["timings"]
    out = {"process start and report": wall - t["total_s"], "demos": t["demos_s"]}
    for alias, e in res["encoders"].items():
        for key, label in (("encoder_s", "encoder"), ("features_s", "features"), ("bc_s", "BC")):
            if e.get(key):
                out[f"{alias}: {label}"] = e[key]
    trained = sum(e.get("encoder_s", 0) + e.get("features_s", 0) + e.get("bc_s", 0) for e in res["encoders"].values())
    out["evaluation"] = t["evaluate_s"]
    out["other (policies, checks)"] = max(0.0, t["train_s"] - trained)
    return out


def _mae_gflop_per_image() -> tuple[float, str]:
    """GFLOP of one training step per image of the sim MAE, and its precision (the engine's amp)."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from mvp_tr.mae.config import mae_sim_config, resolve_amp
    from mvp_tr.mae.model import MaskedAutoencoder

    cfg = mae_sim_config()
    model = MaskedAutoencoder(cfg.model)
    x = torch.randn(8, 3, cfg.model.img_size, cfg.model.img_size)
    with FlopCounterMode(display=False) as fc:
        loss = model(x)[0]
        loss.backward()
    return fc.get_total_flops() / 8 / 1e9, str(resolve_amp(cfg.amp, torch.device("cpu")))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clone", action="store_true", help="time the install too: clone, venv, pip install (command 1)")
    ap.add_argument("--build", action="store_true", help="build the sim MAE here instead of the shipped file")
    ap.add_argument("--under-load", action="store_true", help="rerun beside one other 2-thread job")
    args = ap.parse_args()

    import torch

    from benchmarks.encoders import cpu_model, matmul_peak

    from encoders import cpu_has_bf16

    # emulated bf16 (no AMX / AVX512-BF16) runs a 2048² mm in minutes: a smaller one says the same
    peaks = {"fp32": matmul_peak(torch.float32, "cpu"),
             "bf16": matmul_peak(torch.bfloat16, "cpu", n=2048 if cpu_has_bf16() else 512, repeats=2)}
    print(f"CPU: {cpu_model()}, {os.cpu_count()} cpus; matmul peaks fp32 {peaks['fp32']:.0f}, "
          f"bf16 {peaks['bf16']:.3g} GFLOP/s", flush=True)
    tmp = Path(tempfile.mkdtemp(prefix="first_run_"))
    cwd, python, install = ROOT, sys.executable, 0.0
    if args.clone:
        t0 = time.perf_counter()
        subprocess.run(["git", "clone", "-q", str(ROOT), str(tmp / "repo")], check=True)
        cwd = tmp / "repo"
        subprocess.run([sys.executable, "-m", "venv", ".venv"], cwd=cwd, check=True)
        subprocess.run([".venv/bin/pip", "install", "-q", "-e", ".", "-c", "constraints.txt"], cwd=cwd, check=True)
        python, install = str(cwd / ".venv/bin/python"), time.perf_counter() - t0
    wall, res = _compare(python, cwd, tmp / "home", tmp / "run", args.build)
    idle = stages(wall, res)
    total = install + sum(idle.values())
    print(f"\n{'stage':<34} {'s':>8} {'share':>7}")
    for name, s in ([("install (clone, venv, pip)", install)] if args.clone else []) + list(idle.items()):
        print(f"{name:<34} {s:>8.1f} {100 * s / total:>6.1f}%")
    print(f"{'total':<34} {total:>8.1f}")
    rates = {a: f"{sum(e['successes'])}/{len(e['successes'])}" for a, e in res["encoders"].items()}
    print("success: " + ", ".join(f"{a} {r}" for a, r in rates.items()))
    sim = res["encoders"].get("mae_sim", {})
    if args.build and sim.get("encoder_s"):
        from mvp_tr.mae.config import mae_sim_config

        cfg = mae_sim_config()
        images = cfg.epochs * cfg.data.sim_frames
        gflop, amp = _mae_gflop_per_image()
        rate = images / sim["encoder_s"]
        peak = peaks["bf16" if amp == "bf16" else "fp32"]
        print(f"sim MAE build: {images:,} images in {sim['encoder_s']:.0f} s (rendering included) = {rate:.1f} img/s, "
              f"{gflop:.2f} GFLOP/img ({amp}): {rate * gflop:.0f} GFLOP/s = {100 * rate * gflop / peak:.1f} % of the "
              f"measured peak")
    if args.under_load:
        stop = mp.Event()
        other = mp.Process(target=_burn, args=(stop,))
        other.start()
        try:
            wall2, res2 = _compare(python, cwd, tmp / "home2", tmp / "run2", args.build)
        finally:
            stop.set()
            other.join()
        loaded = stages(wall2, res2)
        print(f"\nbeside one other 2-thread job: {'stage':<28} {'idle s':>8} {'loaded s':>9} {'speed':>7}")
        for name, s in idle.items():
            if s >= 1.0:  # shorter stages are timing noise
                print(f"{'':<30} {name:<28} {s:>8.1f} {loaded[name]:>9.1f} {100 * s / loaded[name]:>6.0f}%")
    print(f"\nfirst run {total / 60:.1f} min on {cpu_model()}: ratio to the 10-minute budget {total / BUDGET_S:.2f} "
          "(target <= 1.00)")


if __name__ == "__main__":
    main()
