"""Retargeting rate: human hand keypoints -> Allegro joint angles, one frame at a time on one core.

For each method (``vector``, ``dexpilot``) a :class:`tasks.retarget.HandRetargeter` follows a stream
of ``--frames`` synthetic keypoint frames, each warm-started from the previous answer, as
teleoperation runs it. The frames are the hand's own forward kinematics in the human layout
(:func:`tasks.retarget.allegro_keypoints`; every joint swings around mid-range with its own phase,
a 100-frame period), turned and shifted into a random camera frame, so every frame pays the frame
estimate too. One core: torch one thread, ``OMP_NUM_THREADS=1``; the rate is from the thread's CPU
time per frame (``time.thread_time``, what the solve costs whatever else the machine runs), the
wall-clock rate and latency percentiles beside it, and the round-trip fingertip error (MuJoCo FK of
the answer vs the keypoints) as a check that the solve did its job (``dexpilot``'s maximum includes
the frames where the stream's thumb comes within 3 cm of the index tip and its pinch prior closes
the pair on purpose). The slowest method's rate is printed last, against the 30 Hz target.

Needs the ``[retarget]`` extra (``pip install -e '.[retarget]' -c constraints.txt``).

Usage:
    python -m benchmarks.retarget [--frames 300] [--methods vector dexpilot] [--warmup 10]
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from tasks.retarget import METHODS, HandRetargeter, allegro_keypoints  # noqa: E402
from tasks.robots.allegro_urdf import ALLEGRO_XML  # noqa: E402
from tasks.sim.hand import hand_joint_limits  # noqa: E402

TARGET_HZ = 30.0
TIPS = [4, 8, 12, 16]


def stream(frames: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Joint angles ``[frames, 16]`` and their keypoints ``[frames, 21, 3]`` in a random camera frame."""
    import mujoco

    limits = hand_joint_limits(mujoco.MjModel.from_xml_path(str(ALLEGRO_XML)))
    mid, half = limits.mean(1), (limits[:, 1] - limits[:, 0]) / 2
    t = np.arange(frames)[:, None]
    q = mid + 0.6 * half * np.sin(2 * np.pi * t / 100 + np.arange(16))
    rng = np.random.default_rng(seed)
    rot, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    rot *= np.sign(np.linalg.det(rot))
    return q, allegro_keypoints(q) @ rot.T + rng.normal(size=3)


def bench(method: str, keypoints: np.ndarray, warmup: int) -> dict:
    t0 = time.perf_counter()
    rt = HandRetargeter(method, scaling=1.0)  # the synthetic points are Allegro-sized
    build = time.perf_counter() - t0
    rt.retarget_sequence(keypoints[:warmup])  # imports, first solves
    rt.reset()
    cpu, wall, out = [], [], []
    for kp in keypoints:
        w, c = time.perf_counter(), time.thread_time()
        out.append(rt.retarget(kp))
        cpu.append(time.thread_time() - c)
        wall.append(time.perf_counter() - w)
    return {"build_s": build, "cpu": np.array(cpu), "wall": np.array(wall), "q": np.stack(out)}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=300)
    p.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    p.add_argument("--warmup", type=int, default=10)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    from benchmarks.encoders import cpu_model

    q, keypoints = stream(args.frames)
    truth = allegro_keypoints(q)[:, TIPS]
    print(f"cpu: {cpu_model()}; torch threads {torch.get_num_threads()}, OMP_NUM_THREADS="
          f"{os.environ['OMP_NUM_THREADS']}; load average {os.getloadavg()[0]:.1f}; {args.frames} frames, warm start")
    print(f"{'method':<10} {'build s':>8} {'Hz (CPU)':>9} {'Hz (wall)':>10} {'p50 ms':>7} {'p99 ms':>7} "
          f"{'tip err p50 mm':>15} {'max mm':>7}")
    rows = {}
    for method in args.methods:
        r = bench(method, keypoints, args.warmup)
        err = 1e3 * np.linalg.norm(allegro_keypoints(r["q"])[:, TIPS] - truth, axis=-1)
        r.update(hz_cpu=len(r["cpu"]) / r["cpu"].sum(), hz_wall=len(r["wall"]) / r["wall"].sum(),
                 err_p50=float(np.median(err)), err_max=float(err.max()))
        rows[method] = r
        print(f"{method:<10} {r['build_s']:>8.2f} {r['hz_cpu']:>9.1f} {r['hz_wall']:>10.1f} "
              f"{1e3 * np.percentile(r['wall'], 50):>7.1f} {1e3 * np.percentile(r['wall'], 99):>7.1f} "
              f"{r['err_p50']:>15.2f} {r['err_max']:>7.2f}")
    slowest = min(rows, key=lambda m: rows[m]["hz_cpu"])
    print(f"slowest: {slowest} at {rows[slowest]['hz_cpu']:.1f} Hz on one core "
          f"(CPU time; target >= {TARGET_HZ:.0f} Hz)")
    return rows


if __name__ == "__main__":
    main()
