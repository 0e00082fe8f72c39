"""ReachBlock steps/s through ``TaskEnv.step`` vs a bare MuJoCo step+render loop.

Both loops use the same compiled model, the same physics sub-steps per 200 ms control step and
the same renderer settings (224 x 224 wrist camera, fast quality); torch runs on one thread.
"One core" is meant literally: torch uses one thread and Mesa llvmpipe rasterises in the calling
thread (``LP_NUM_THREADS=0`` unless set), so each loop's thread CPU time (``time.thread_time``) is
its full cost and does not depend on what else runs on a shared machine. The two loops run in
alternating blocks of ``--block`` steps; like ``timeit``, each rate comes from a loop's fastest
block (the one least disturbed by other processes), and the ratio is of those CPU-time rates.
With ``--parallel`` it also times a torchrl ``ParallelEnv`` of 2 workers vs 1 (spawn; ~10 s startup).

Usage:
    python -m benchmarks.sim_step [--rounds 20] [--block 25] [--parallel]
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "0")  # llvmpipe renders in the calling thread: one core

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

import tasks  # noqa: E402


def _make_reach_env():
    import tasks as _tasks  # spawned workers import the package themselves

    return _tasks.make_env("reach_block", cameras=("wrist",), image_size=224, seed=0, max_steps=10**9)


class BareLoop:
    """mj_step x substeps + update_scene + render on the task's own compiled model and renderer settings."""

    def __init__(self):
        self.core = tasks.make_core("reach_block", cameras=("wrist",), image_size=224, seed=0)
        self.core.reset()
        self.core.render()  # creates the renderer with the task's fast settings
        self.ctrl = self.core.data.ctrl.copy()
        self.rng = np.random.default_rng(0)

    def run(self, steps: int) -> float:
        model, data, renderer = self.core.model, self.core.data, self.core._renderer
        substeps = self.core.config.substeps
        deltas = self.rng.uniform(-0.02, 0.02, size=(steps, model.nu))
        t0, c0 = time.perf_counter(), time.thread_time()
        for i in range(steps):
            self.ctrl += deltas[i]
            data.ctrl[:] = self.ctrl
            mujoco.mj_step(model, data, nstep=substeps)
            renderer.update_scene(data, camera="wrist")
            renderer.render()
        return time.perf_counter() - t0, time.thread_time() - c0


class EnvLoop:
    """The same control steps through the torchrl TaskEnv (safety layer, observation, specs)."""

    def __init__(self):
        self.env = _make_reach_env()
        self.td = self.env.reset()
        self.rng = np.random.default_rng(0)

    def run(self, steps: int) -> float:
        actions = torch.as_tensor(self.rng.uniform(-0.02, 0.02, size=(steps, 8)), dtype=torch.float32)
        td, env = self.td, self.env
        t0, c0 = time.perf_counter(), time.thread_time()
        for i in range(steps):
            td["action"] = actions[i]
            td = env.step(td)["next"]
        self.td = td
        return time.perf_counter() - t0, time.thread_time() - c0


def bench_parallel(workers: int, steps: int) -> float:
    from torchrl.envs import ParallelEnv

    env = ParallelEnv(workers, _make_reach_env)
    td = env.reset()
    for _ in range(5):
        td = env.step(env.rand_action(td))["next"]
    t0 = time.perf_counter()
    for _ in range(steps):
        td = env.step(env.rand_action(td))["next"]
    rate = workers * steps / (time.perf_counter() - t0)
    env.close()
    return rate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=20)
    parser.add_argument("--block", type=int, default=25)
    parser.add_argument("--parallel", action="store_true", help="also time ParallelEnv 2 vs 1 workers")
    args = parser.parse_args()
    torch.set_num_threads(1)
    bare, env = BareLoop(), EnvLoop()
    bare.run(10), env.run(10)  # warm-up
    wall_bare, wall_env, cpu_bare, cpu_env = [], [], [], []
    for _ in range(args.rounds):
        wb, cb = bare.run(args.block)
        we, ce = env.run(args.block)
        wall_bare.append(wb), cpu_bare.append(cb), wall_env.append(we), cpu_env.append(ce)
    n = args.block
    rows = [("bare mujoco step+render, CPU time", n / min(cpu_bare)),
            ("TaskEnv.step reach_block, CPU time", n / min(cpu_env)),
            ("bare mujoco step+render, wall clock", n / min(wall_bare)),
            ("TaskEnv.step reach_block, wall clock", n / min(wall_env))]
    if args.parallel:
        p1 = bench_parallel(1, 100)
        p2 = bench_parallel(2, 100)
        rows += [("ParallelEnv 1 worker", p1), ("ParallelEnv 2 workers (total)", p2)]
    print(f"{'loop (224x224 wrist camera, 5 Hz control)':<44} {'steps/s':>9}")
    for name, rate in rows:
        print(f"{name:<44} {rate:>9.1f}")
    if args.parallel:
        print(f"ParallelEnv 2 vs 1 workers: {p2 / p1:.2f}x")
    print(f"TaskEnv / bare ratio (CPU time, best of {args.rounds} blocks): {min(cpu_bare) / min(cpu_env):.2f}x "
          "(target >= 0.8x, >= 150 steps/s)")


if __name__ == "__main__":
    main()
