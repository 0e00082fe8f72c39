"""Check every scripted expert: success on the fixed test and validation variations and on random resets.

Run it after anything that can change the physics (a MuJoCo release, a contact parameter, a new
task)::

    python -m tasks.verify                         # every task: 16 test + 9 val variations, 3 seeds x 100 resets
    python -m tasks.verify --tasks pick_cube,pick_fruit --resets 20 --seeds 0

It prints one row per task (test and validation variations solved, random-reset successes per
seed, mean episode length) with the MuJoCo version, and exits 1 when a task misses
``--min-variations`` test or ``--min-val`` validation variations (default all of each) or
``--min-resets`` (default 95 %) on any seed. Experts run on the bare simulator core at 16 px
(they read privileged state, not pixels).
"""

from __future__ import annotations

import argparse
import sys
import time

__all__ = ["expert_success", "main"]


def expert_success(name: str, *, variations: bool = True, val: bool = True, resets: int = 100, seed: int = 0,
                   image_size: int = 16) -> tuple[list[bool], list[bool], list[bool], list[int]]:
    """Run task ``name``'s expert on the simulator core.

    Returns:
        ``(per_variation, per_val, per_reset, lengths)``: success of each fixed test variation
        (empty when ``variations`` is False), of each validation variation (empty when ``val`` is
        False), of each of ``resets`` random resets drawn with ``seed``, and every episode's length
        in control steps.

    Example:
        >>> per_variation, per_val, per_reset, _ = expert_success("reach_block", resets=2)
        >>> len(per_variation), len(per_val), len(per_reset)
        (16, 9, 2)
    """
    import tasks

    core = tasks.make_sim(name, image_size=image_size, seed=seed)
    policy = tasks.expert(name)(core)
    lengths: list[int] = []

    def episode() -> bool:
        core.reset()
        for step in range(1, core.max_steps + 1):
            _, _, terminated, truncated, info = core.step(policy.act())
            if terminated or truncated:
                break
        lengths.append(step)
        return bool(info["success"])

    try:
        per_split = {}
        for split, n, wanted in (("test", core.num_variations, variations), ("val", core.num_val_variations, val)):
            per_split[split] = []
            for k in range(n if wanted else 0):
                core.set_variation(k, split)
                per_split[split].append(episode())
        core.set_variation(None)
        per_reset = [episode() for _ in range(resets)]
    finally:
        core.close()
    return per_split["test"], per_split["val"], per_reset, lengths


def main(argv=None) -> int:
    import mujoco
    from tqdm import tqdm

    import tasks

    parser = argparse.ArgumentParser(prog="python -m tasks.verify", description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", default=",".join(tasks.list_tasks()), help="comma-separated task names")
    parser.add_argument("--resets", type=int, default=100, help="random resets per seed")
    parser.add_argument("--seeds", default="0,1,2", help="comma-separated seeds of the random resets")
    parser.add_argument("--min-variations", type=int, default=None, help="required test variations (default: all)")
    parser.add_argument("--min-val", type=int, default=None, help="required validation variations (default: all)")
    parser.add_argument("--min-resets", type=float, default=0.95, help="required share of random resets per seed")
    args = parser.parse_args(argv)
    names = [n for n in args.tasks.split(",") if n]
    seeds = [int(s) for s in args.seeds.split(",") if s]
    print(f"experts on mujoco {mujoco.__version__}: {len(names)} task(s), 16 test + 9 val variations, "
          f"seeds {seeds} x {args.resets} resets")
    rows, failed = [], []
    for name in tqdm(names, desc="tasks", unit="task"):
        t0 = time.perf_counter()
        per_variation, per_val, lengths, by_seed = [], [], [], []
        for i, seed in enumerate(seeds):
            pv, pval, pr, ln = expert_success(name, variations=(i == 0), val=(i == 0), resets=args.resets, seed=seed)
            per_variation += pv
            per_val += pval
            by_seed.append(sum(pr))
            lengths += ln
        need_v = len(per_variation) if args.min_variations is None else args.min_variations
        need_val = len(per_val) if args.min_val is None else args.min_val
        ok = (sum(per_variation) >= need_v and sum(per_val) >= need_val
              and all(s >= args.min_resets * args.resets for s in by_seed))
        if not ok:
            failed.append(name)
        rows.append((name, _solved(per_variation), _solved(per_val),
                     " ".join(f"{s}/{args.resets}" for s in by_seed), f"{sum(lengths) / max(len(lengths), 1):.1f}",
                     f"{time.perf_counter() - t0:.0f}", "ok" if ok else "FAIL"))
    head = ("task", "test variations", "val variations", "random resets by seed", "mean steps", "s", "")
    widths = [max(len(str(r[i])) for r in rows + [head]) for i in range(len(head))]
    for row in [head] + rows:
        print("  ".join(str(c).ljust(w) for c, w in zip(row, widths)).rstrip())
    if failed:
        print(f"FAILED: {', '.join(failed)}")
    return 1 if failed else 0


def _solved(outcomes: list[bool]) -> str:
    missed = [k for k, s in enumerate(outcomes) if not s]
    return f"{sum(outcomes)}/{len(outcomes)}" + (f" (missed {missed})" if missed else "")


if __name__ == "__main__":
    sys.exit(main())
