"""A small study grid run serially, one compare per cell, vs as a parallel study sharing its caches.

    python -m benchmarks.studies [--task reach_block] [--demos 5 10] [--variations 4] [--jobs 2] [--quick]

The grid is 2 encoders x 2 demo counts x 2 seeds (8 trainings, each evaluated on the same
variations). The same work both ways:

* **serial** (the reference: what a loop of commands does): one ``python -m recipes.compare`` per
  (encoder, demos, seed), one after another, each with its own feature cache (no cell reuses
  another's features); demos are collected once per seed, as every compare run reuses them.
* **study**: ``python -m recipes.sample_complexity -m hydra/launcher=local`` with one job per seed
  (``--jobs`` processes, one torch thread each when more than one), every cell of a seed in one process, both
  encoders of a cell evaluated per variation in turn, the per-episode feature cache shared by the
  nested demo subsets.

Both start from the same collected demos (collected before the clocks start) and print their
success counts, which must agree. Prints the CPU model, then the table, the ratio last
(target >= 1.6x on 2 cores).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

ENCODERS = ("mae_sim", "mae_sim_random")


def _run(cmd: list[str], env: dict) -> float:
    t0 = time.perf_counter()
    out = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if out.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({out.returncode}):\n{out.stdout[-3000:]}\n{out.stderr[-3000:]}")
    return time.perf_counter() - t0


def _successes(root: Path) -> dict:
    """(encoder, demos, seed) -> successes, from every results.json under ``root``."""
    out = {}
    for p in sorted(root.rglob("results.json")):
        doc = json.loads(p.read_text())
        for alias, e in doc["encoders"].items():
            out[(alias, doc["demos"], doc["seed"])] = sum(map(bool, e["successes"]))
    return out


def main(argv=None) -> float:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="reach_block")
    p.add_argument("--demos", type=int, nargs=2, default=[5, 10])
    p.add_argument("--variations", type=int, default=4)
    p.add_argument("--epochs", type=int, default=100, help="BC epochs on the frozen features")
    p.add_argument("--image-size", type=int, default=112)
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--quick", action="store_true", help="1 and 2 demos, 2 variations, 10 epochs (a smoke run)")
    args = p.parse_args(argv)
    if args.quick:
        args.demos, args.variations, args.epochs = [1, 2], 2, 10

    from benchmarks.encoders import cpu_model
    from mvp_tr.mae.sim import mae_sim_path
    from mvp_tr.study.compare import prepare_demos

    mae_sim_path()  # built once beforehand (minutes the first time), outside both clocks
    tmp = Path(tempfile.mkdtemp(prefix="studies_bench_"))
    seeds = (0, 1)
    common = [f"task={args.task}", f"variations={args.variations}", f"image_size={args.image_size}",
              f"bc.epochs={args.epochs}", f"bc.warmup_epochs={max(1, args.epochs // 10)}", "progress=false"]
    demos_root = tmp / "demos_root"
    for s in seeds:  # the same demos for both sides, collected before either clock starts
        prepare_demos(args.task, max(args.demos), camera="wrist", image_size=args.image_size, seed=s,
                      data_root=str(demos_root), progress=False)
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}

    serial_s = 0.0
    for e in ENCODERS:
        for n in args.demos:
            for s in seeds:
                run_root = tmp / "serial" / f"{e}-{n}-{s}"
                shutil.copytree(demos_root / "demos", run_root / "data" / "demos")   # own cache, same demos
                serial_s += _run([sys.executable, "-m", "recipes.compare", *common, f"encoders=[{e}]", f"demos={n}",
                                  f"seed={s}", f"data_root={run_root / 'data'}", f"hydra.run.dir={run_root / 'run'}"],
                                 env)
    study_data = tmp / "study" / "data"
    shutil.copytree(demos_root / "demos", study_data / "demos")
    study_s = _run([sys.executable, "-m", "recipes.sample_complexity", "-m", "hydra/launcher=local",
                    f"hydra.launcher.n_jobs={args.jobs}", *common, f"encoders=[{','.join(ENCODERS)}]",
                    f"demos=[{args.demos[0]},{args.demos[1]}]", "seeds=[0],[1]", f"data_root={study_data}",
                    f"hydra.sweep.dir={tmp / 'study' / 'sweep'}"],
                   {**env, "OMP_NUM_THREADS": "1"} if args.jobs > 1 else env)  # jobs x 1 thread: no oversubscription

    a, b = _successes(tmp / "serial"), _successes(tmp / "study" / "sweep")
    print(f"cpu: {cpu_model()}, {os.cpu_count()} cores; grid {len(ENCODERS)} encoders x demos {args.demos} x "
          f"seeds {list(seeds)} on {args.task}, {args.variations} variations, {args.epochs} BC epochs")
    print(f"{'run':<44} {'cells':>5} {'wall s':>8}")
    print(f"{'serial: one recipes.compare per cell':<44} {len(a):>5} {serial_s:>8.1f}")
    print(f"{'study: sample_complexity, joblib x' + str(args.jobs) + ', shared cache':<44} {len(b):>5} {study_s:>8.1f}")
    same = a == b
    print(f"same successes in every (encoder, demos, seed): {same}" + ("" if same else f"\n  serial {a}\n  study  {b}"))
    if not same and args.jobs > 1:
        print("  (the study's jobs run one torch thread each, the serial runs all cores: float sums differ in their "
              "last bits, which moves BC at the margins; --jobs 1 runs both with the same threads)")
    ratio = serial_s / study_s
    print(f"study / serial speed: {ratio:.2f}x (target >= 1.6x)")
    shutil.rmtree(tmp, ignore_errors=True)
    return ratio


if __name__ == "__main__":
    main()
