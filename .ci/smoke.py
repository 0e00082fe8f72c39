"""Newest-release smoke: import every module, build every task and encoder, run one tiny compare.

Run by ``.ci/run`` in a second environment installed without ``constraints.txt`` and with the
upper bounds of the pinned libraries lifted, so that the next upstream release that breaks us is
reported before a user meets it. Exits non-zero on the first failing stage; ``.ci/run`` turns that
into a warning, it never blocks a landing.

    python .ci/smoke.py [--work DIR]
"""

from __future__ import annotations

import argparse
import importlib
import os
import pkgutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("mvp_tr", "encoders", "tasks", "recipes")


def stage(name):
    def deco(fn):
        def run(*args):
            t0 = time.perf_counter()
            print(f"smoke: {name} ...", flush=True)
            fn(*args)
            print(f"smoke: {name} ok ({time.perf_counter() - t0:.0f} s)", flush=True)
        return run
    return deco


@stage("import every module")
def import_all():
    for package in PACKAGES:
        pkg = importlib.import_module(package)
        for info in pkgutil.walk_packages(pkg.__path__, prefix=f"{package}."):
            if not info.name.endswith("__main__"):
                importlib.import_module(info.name)


@stage("build, reset and step every task (check_env_specs, gymnasium id)")
def build_tasks():
    import gymnasium
    from torchrl.envs.utils import check_env_specs

    import tasks

    for name in tasks.list_tasks():
        env = tasks.make_env(name, image_size=32, seed=0)
        check_env_specs(env)
        env.rollout(3, policy=tasks.expert(name)(env))
        env.close()
        genv = gymnasium.make(tasks.gym_id(name), image_size=32)
        genv.reset(seed=0)
        genv.step(genv.action_space.sample())
        genv.close()


@stage("build every encoder (random weights) and run one image")
def build_encoders():
    import torch

    import encoders

    for name in encoders.list_encoders():
        enc = encoders.create_encoder(name, weights="random", precision="fp32")
        out = enc(torch.zeros(1, 3, 64, 64, dtype=torch.uint8))
        assert out.shape == (1, enc.embed_dim), (name, tuple(out.shape))


@stage("recipes.compare on 2 demos")
def compare(work: Path):
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    cmd = [sys.executable, "-m", "recipes.compare", "task=pick_cube", "encoders=[mae_sim_random,scratch_convnet]", "demos=2",
           "variations=2", "bc.epochs=20", "bc.warmup_epochs=2", "bc_end_to_end.epochs=1", "bc_end_to_end.warmup_epochs=0", "progress=false",
           f"data_root={work / 'data'}", f"hydra.run.dir={work / 'run'}"]
    out = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=1200)
    if out.returncode != 0 or not (work / "run" / "results.json").exists():
        raise RuntimeError(f"recipes.compare failed (exit {out.returncode}):\n{out.stderr[-3000:]}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, default=None, help="scratch folder (default: a temporary one)")
    args = parser.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ["HF_HUB_OFFLINE"] = "1"
    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or Path(tmp)
        os.environ["MVP_TR_HOME"] = str(work / "home")
        import_all()
        build_tasks()
        build_encoders()
        compare(work)
    return 0


if __name__ == "__main__":
    sys.exit(main())
