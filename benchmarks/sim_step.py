"""Steps/s of every task through ``TaskEnv.step`` vs a bare MuJoCo step+render loop, and batched envs 2 vs 1.

For each task both loops use the same compiled scene, the same physics sub-steps per 200 ms
control step and the same renderer settings (224 x 224 wrist camera, fast quality), and follow the
same periodic joint motion from the same start state (variation 0). The bare loop is what a user
of plain ``mujoco`` writes: ``data.ctrl[:7] = target`` (the hand's 16 actuators for the Allegro
tasks); ``mj_step(nstep=50); renderer.update_scene;
renderer.render()``. The env loop is the full torchrl path: safety layer, success check, proprio,
CHW image, output TensorDict, ``EnvBase.step``.

"One core" is meant literally: torch uses one thread and Mesa llvmpipe rasterises in the calling
thread (``LP_NUM_THREADS=0`` unless set), so each loop's thread CPU time (``time.thread_time``) is
its full cost and does not depend much on what else runs on a shared machine. The two loops run in
alternating blocks of ``--block`` steps; like ``timeit``, each rate comes from a loop's fastest
block (the one least disturbed by other processes), and the ratio is of those CPU-time rates.
Then the batched env ``tasks.make_env(task, num_envs=N)`` (torchrl's ``ParallelEnv``, spawn) with
1 and 2 workers is timed on the wall clock after start-up (random actions drawn before the clock
starts; the 1- and 2-worker envs alternate blocks of ``--block`` steps and each rate is its
fastest block). Beside it, 1 and 2 independent processes each step their own
``TaskEnv`` ("indep": the same random actions from random resets, no parent, no communication,
started together and timed over one common window): what two free-running simulators get from the
machine at that moment, against which the lock-step batched envs can be read. The 2-vs-1 ratios
need two idle cores.

With the ``[metaworld]`` extra importable (its own venv, docs/external.md) it also measures
``metaworld/drawer-open`` the same way: the bare loop is what a MetaWorld user writes,
``env.step(action); renderer.update_scene(data, camera="gripperPOV"); renderer.render()`` on the
task's own env and renderer settings, against ``TaskEnv.step``; both follow the same periodic hand
motion from test variation 0 and restart it (outside the clock) before MetaWorld's 500-step limit.
Without the extra that row prints "skipped: needs the [metaworld] venv".

Usage:
    python -m benchmarks.sim_step [--tasks reach_block close_fridge] [--rounds 20] [--block 25]
                                  [--parallel-rounds 8] [--no-parallel] [--readout]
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

SIZE = 224
ENV_KW = dict(cameras=("wrist",), image_size=SIZE, max_steps=10**9)  # every loop's env


def _make_env(task: str):
    return tasks.make_env(task, seed=0, **ENV_KW)


def _targets(centre: np.ndarray, steps: int, start: int) -> np.ndarray:
    """Joint targets ``[steps, n]``: every joint swings around the task's centre pose (0.15 rad for
    the arm, 0.1 rad for the hand, inside its limits) with a 40-step period.

    Both loops follow this same bounded, periodic motion from the same start state, so they render
    the same frames (llvmpipe's cost depends on what is on screen) and simulate the same contacts.
    """
    t = np.arange(start, start + steps)[:, None]
    amplitude = 0.15 if len(centre) == 7 else 0.1
    return centre + amplitude * np.sin(2 * np.pi * t / 40 + np.arange(len(centre)))


def _joints(core) -> tuple[np.ndarray, object]:
    """The centre pose of a task's robot and the actuators its joints drive (the arm's 7, the hand's 16)."""
    centre = core.centre_pose()
    return centre, getattr(core, "hand_ctrl", slice(0, len(centre)))


class BareLoop:
    """mj_step x substeps + update_scene + render on the task's own compiled model and renderer settings."""

    def __init__(self, task: str):
        self.core = tasks.make_sim(task, seed=0, **ENV_KW)
        self.core.set_variation(0)
        self.core.reset()
        self.core.render()  # creates the renderer with the task's fast settings
        self.t = 0

    def run(self, steps: int) -> tuple[float, float]:
        model, data, renderer = self.core.model, self.core.data, self.core.renderer.mujoco_renderer
        substeps = self.core.config.substeps
        centre, ctrl = _joints(self.core)
        targets = _targets(centre, steps, self.t + 1)
        self.t += steps
        t0, c0 = time.perf_counter(), time.thread_time()
        for i in range(steps):
            data.ctrl[ctrl] = targets[i]
            mujoco.mj_step(model, data, nstep=substeps)
            renderer.update_scene(data, camera="wrist")
            renderer.render()
        return time.perf_counter() - t0, time.thread_time() - c0

    def close(self):
        self.core.close()


def _run(env, td, actions):
    """Step ``env`` through ``actions`` from ``td``; returns the last ``"next"`` TensorDict."""
    for a in actions:
        td["action"] = a
        td = env.step(td)["next"]
    return td


class EnvLoop:
    """The same control steps through the torchrl TaskEnv (safety layer, observation, TensorDicts)."""

    def __init__(self, task: str):
        self.env = _make_env(task)
        self.env.set_variation(0)
        self.td = self.env.reset()
        self.t = 0

    def run(self, steps: int) -> tuple[float, float]:
        centre, _ = _joints(self.env.core)
        targets = _targets(centre, steps + 1, self.t)
        actions = torch.zeros(steps, self.env.action_dim)
        actions[:, :len(centre)] = torch.as_tensor(np.diff(targets, axis=0), dtype=torch.float32)  # deltas, within the cap
        self.t += steps
        t0, c0 = time.perf_counter(), time.thread_time()
        self.td = _run(self.env, self.td, actions)
        return time.perf_counter() - t0, time.thread_time() - c0

    def close(self):
        self.env.close()


MW_TASK = "metaworld/drawer-open"
MW_KW = dict(cameras=("wrist",), image_size=SIZE, max_steps=500)  # 500: MetaWorld's own episode limit
MW_EPISODE = 400  # both MetaWorld loops restart variation 0 before that limit, outside the clock


def _env_kw(task: str) -> dict:
    return MW_KW if task.startswith("metaworld/") else ENV_KW


def _mw_actions(steps: int, start: int) -> np.ndarray:
    """MetaWorld commands ``[steps, 4]`` float32: the hand circles (+-5 mm per step) and the gripper
    opens and closes with a 40-step period, the same in both loops."""
    t = np.arange(start, start + steps)[:, None]
    return (0.5 * np.sin(2 * np.pi * t / 40 + np.arange(4))).astype(np.float32)


class MetaWorldEnvLoop:
    """The MetaWorld commands through the torchrl TaskEnv, restarted at variation 0 (off the clock)."""

    def __init__(self, task: str):
        self.env = tasks.make_env(task, seed=0, **MW_KW)
        self.t = MW_EPISODE

    def _restart(self, steps: int) -> np.ndarray:
        if self.t + steps > MW_EPISODE:
            self.env.set_variation(0)
            self.td, self.t = self.env.reset(), 0
        self.t += steps
        return _mw_actions(steps, self.t - steps)

    def run(self, steps: int) -> tuple[float, float]:
        actions = torch.as_tensor(self._restart(steps))
        t0, c0 = time.perf_counter(), time.thread_time()
        self.td = _run(self.env, self.td, actions)
        return time.perf_counter() - t0, time.thread_time() - c0

    def close(self):
        self.env.close()


class MetaWorldBareLoop(MetaWorldEnvLoop):
    """``env.step`` + update_scene + render on the same MetaWorld env, model and renderer settings."""

    def run(self, steps: int) -> tuple[float, float]:
        actions = self._restart(steps)  # the reset renders once: the renderer has the task's settings
        env, renderer = self.env.core.env, self.env.core.renderer.mujoco_renderer
        t0, c0 = time.perf_counter(), time.thread_time()
        for a in actions:
            env.step(a)
            renderer.update_scene(env.data, camera="gripperPOV")  # the pipeline's wrist camera
            renderer.render()
        return time.perf_counter() - t0, time.thread_time() - c0


def _metaworld_tasks(requested: list[str]) -> list[str]:
    """``requested`` if MetaWorld is importable here, else ``[]`` after one line saying so."""
    import importlib.util

    if requested and importlib.util.find_spec("metaworld") is None:
        print(f"{requested[0]}: skipped: needs the [metaworld] venv (docs/external.md)")
        return []
    return requested


def bench_single(task: str, rounds: int, block: int) -> dict:
    """CPU-time and wall-clock steps/s of the bare loop and the env loop (fastest of ``rounds`` blocks)."""
    mw = task.startswith("metaworld/")
    bare, env = (MetaWorldBareLoop(task), MetaWorldEnvLoop(task)) if mw else (BareLoop(task), EnvLoop(task))
    bare.run(10), env.run(10)  # warm-up
    wall_bare, wall_env, cpu_bare, cpu_env = [], [], [], []
    for _ in range(rounds):
        wb, cb = bare.run(block)
        we, ce = env.run(block)
        wall_bare.append(wb), cpu_bare.append(cb), wall_env.append(we), cpu_env.append(ce)
    bare.close(), env.close()
    return {"bare_cpu": block / min(cpu_bare), "env_cpu": block / min(cpu_env),
            "bare_wall": block / min(wall_bare), "env_wall": block / min(wall_env)}


PARALLEL_KINDS = ("parallel",)  # tasks.make_env(task, num_envs=N): torchrl's ParallelEnv
COLUMNS = PARALLEL_KINDS + ("indep",)  # + free-running independent processes


def _batched_env(task: str, workers: int, kind: str):
    return tasks.make_env(task, num_envs=workers, seed=0, **_env_kw(task))


def bench_parallel(task: str, kind: str, rounds: int, block: int) -> tuple[float, float]:
    """Total env-steps/s (wall clock) of one batched env ``kind`` with 1 and with 2 workers.

    Kind ``"parallel"``: ``tasks.make_env(task, num_envs=N)`` (torchrl's ``ParallelEnv``). Both envs are started first;
    then blocks of ``block`` steps alternate between them for ``rounds`` rounds, and each rate is its
    fastest block (as for the single-env loops). The random actions are drawn before the clock starts.
    """
    envs, tds, best = {}, {}, {1: 0.0, 2: 0.0}
    try:
        for n in (1, 2):
            envs[n] = env = _batched_env(task, n, kind)
            tds[n] = _run(env, env.reset(), [env.action_spec.rand() for _ in range(5)])  # warm-up
        for _ in range(rounds):
            for n, env in envs.items():
                actions = [env.action_spec.rand() for _ in range(block)]
                t0 = time.perf_counter()
                tds[n] = _run(env, tds[n], actions)
                best[n] = max(best[n], n * block / (time.perf_counter() - t0))
        return best[1], best[2]
    finally:
        for env in envs.values():
            env.close()


def _independent_worker(task: str, seed: int, steps: int, start, out) -> None:
    torch.set_num_threads(1)
    env = tasks.make_env(task, seed=seed, **_env_kw(task))
    actions = [env.action_spec.rand() for _ in range(steps + 5)]
    td = _run(env, env.reset(), actions[:5])  # warm-up
    start.wait()  # every process is built and warm: all start together
    t0 = time.monotonic()  # CLOCK_MONOTONIC: one clock for all processes
    _run(env, td, actions[5:])
    out.put((t0, time.monotonic()))
    env.close()


def bench_independent(task: str, rounds: int, block: int, tries: int = 2) -> tuple[float, float]:
    """Total steps/s of 1 and of 2 independent processes, each stepping its own ``TaskEnv`` with random
    actions from random resets (as the batched envs do) but with no parent and no communication,
    started together and timed over one common window; fastest of ``tries`` alternating tries."""
    import multiprocessing as mp

    ctx, steps = mp.get_context("spawn"), rounds * block
    best = {1: 0.0, 2: 0.0}
    for _ in range(tries):
        for n in (1, 2):
            start, out = ctx.Barrier(n), ctx.Queue()
            procs = [ctx.Process(target=_independent_worker, args=(task, i, steps, start, out), daemon=True)
                     for i in range(n)]
            for p in procs:
                p.start()
            try:
                spans = [out.get(timeout=300) for _ in procs]
            finally:
                for p in procs:
                    p.join(10)
                    if p.is_alive():
                        p.kill()
            window = max(t1 for _, t1 in spans) - min(t0 for t0, _ in spans)
            best[n] = max(best[n], n * steps / window)
    return best[1], best[2]


def _fused_readout(core) -> dict:
    """The removed fast readout (kept here only to re-measure it): ``mjv_updateScene`` + ``mjr_render``
    + ``mjr_readPixels`` on ``mujoco.Renderer``'s private fields, the vertical flip fused into one
    CHW split with opencv (installed by hand: ``--readout`` says so when it is missing). Product code
    renders through the public ``Renderer`` API."""
    import cv2

    r = core.renderer.mujoco_renderer
    cam = mujoco.MjvCamera()
    cam.type, cam.fixedcamid = mujoco.mjtCamera.mjCAMERA_FIXED, core.model.camera("wrist").id
    hwc = np.empty((SIZE, SIZE, 3), dtype=np.uint8)
    flipped = np.empty_like(hwc)
    mujoco.mjv_updateScene(core.model, core.data, r._scene_option, None, cam, mujoco.mjtCatBit.mjCAT_ALL.value,
                           r._scene)
    r._gl_context.make_current()
    mujoco.mjr_render(r._rect, r._scene, r._mjr_context)
    mujoco.mjr_readPixels(hwc, None, r._rect, r._mjr_context)
    chw = np.empty((3, SIZE, SIZE), dtype=np.uint8)
    cv2.split(cv2.flip(hwc, 0, dst=flipped), [chw[0], chw[1], chw[2]])
    return {"wrist": chw}


def bench_readout(task: str, rounds: int, block: int) -> tuple[float, float]:
    """Frames/s (thread CPU time, best block) of the public render path vs the removed fused readout."""
    core = tasks.make_sim(task, seed=0, **ENV_KW)
    core.set_variation(0)
    core.reset()
    stock = core.render()["wrist"]
    assert np.array_equal(stock, _fused_readout(core)["wrist"].transpose(1, 2, 0)), "the two readouts disagree"  # HWC vs CHW
    best = {"public": 0.0, "fused": 0.0}
    for _ in range(rounds):
        for name, fn in (("public", core.render), ("fused", lambda: _fused_readout(core))):
            c0 = time.thread_time()
            for _ in range(block):
                fn()
            best[name] = max(best[name], block / max(time.thread_time() - c0, 1e-9))
    core.close()
    return best["public"], best["fused"]


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=None,
                        help=f"default: every registered task and {MW_TASK} (with the [metaworld] extra)")
    parser.add_argument("--rounds", type=int, default=20)
    parser.add_argument("--block", type=int, default=25)
    parser.add_argument("--parallel-rounds", type=int, default=8,
                        help="alternating blocks of --block steps per batched env and worker count")
    parser.add_argument("--readout", action="store_true",
                        help="only time the public render path against the removed fused readout")
    parser.add_argument("--no-parallel", action="store_true",
                        help="skip the batched envs and independent processes (the 2 vs 1 timings)")
    args = parser.parse_args(argv)
    mw_names = [n for n in (args.tasks or [MW_TASK]) if n.startswith("metaworld/")]
    names = [n for n in (args.tasks or tasks.list_tasks()) if not n.startswith("metaworld/")]
    unknown = sorted(set(names) - set(tasks.list_tasks()))
    if unknown:
        raise SystemExit(f"unknown task(s) {unknown}; choose from {tasks.list_tasks()}")
    torch.set_num_threads(1)
    if args.readout:
        try:
            import cv2  # noqa: F401  (the removed readout used it; the project no longer depends on OpenCV)
        except ImportError:
            raise SystemExit("--readout re-measures the removed fused readout, which needs OpenCV: "
                             "pip install opencv-python-headless (not a dependency of mvp_tr)") from None
        print(f"frames/s of one {SIZE}x{SIZE} wrist frame (thread CPU time, best of {args.rounds} blocks)")
        print(f"{'task':<13} {'public':>9} {'fused':>9}")
        gains = {}
        for name in names:
            public, fused = bench_readout(name, args.rounds, args.block)
            gains[name] = fused / public
            print(f"{name:<13} {public:>9.1f} {fused:>9.1f}")
        ratios = sorted(gains.values())
        print(f"fused readout / public render over {len(ratios)} task(s): median {ratios[len(ratios) // 2]:.2f}x, "
              f"range {ratios[0]:.2f}-{ratios[-1]:.2f}x (a private API stays only at >= 1.2x)")
        return gains
    results = {}
    for name in names + _metaworld_tasks(mw_names):
        r = bench_single(name, args.rounds, args.block)
        r["ratio"] = r["env_cpu"] / r["bare_cpu"]
        if not args.no_parallel:
            for kind in PARALLEL_KINDS:
                r[f"{kind}1"], r[f"{kind}2"] = bench_parallel(name, kind, args.parallel_rounds, args.block)
            r["indep1"], r["indep2"] = bench_independent(name, args.parallel_rounds, args.block)
        results[name] = r
    if not results:
        return results
    head = f"{'task':<13} {'bare CPU':>9} {'env CPU':>9} {'bare wall':>9} {'env wall':>9}"
    if not args.no_parallel:
        head += "".join(f" {f'{kind} {n}':>9}" for kind in COLUMNS for n in (1, 2))
    print(f"steps/s, {SIZE}x{SIZE} wrist camera, 5 Hz control (one core; CPU = thread CPU time)")
    print(head)
    for name, r in results.items():
        line = f"{name:<13} {r['bare_cpu']:>9.1f} {r['env_cpu']:>9.1f} {r['bare_wall']:>9.1f} {r['env_wall']:>9.1f}"
        if not args.no_parallel:
            line += "".join(f" {r[f'{kind}{n}']:>9.1f}" for kind in COLUMNS for n in (1, 2))
        print(line)
    print()
    for name, r in results.items():
        line = f"{name:<13} TaskEnv / bare (CPU time, best of {args.rounds} blocks): {r['ratio']:.2f}x"
        if not args.no_parallel:
            line += "   2 vs 1 workers: " + ", ".join(f"{kind} {r[f'{kind}2'] / r[f'{kind}1']:.2f}x"
                                                      for kind in COLUMNS)
        print(line)
    worst = min(results, key=lambda n: results[n]["ratio"])
    slowest = min(r["env_cpu"] for r in results.values())
    if not args.no_parallel:
        par = min(r["parallel2"] / r["parallel1"] for r in results.values())
        print(f"make_env(num_envs=N) 2 vs 1 workers, lowest over tasks: {par:.2f}x (target >= 1.7x)")
    print(f"TaskEnv / bare ratio, lowest over {len(results)} task(s) ({worst}): {results[worst]['ratio']:.2f}x "
          f"(target >= 0.8x; slowest env {slowest:.0f} steps/s, target >= 150)")
    return results


if __name__ == "__main__":
    main()
