"""Benchmarks: ``python -m benchmarks.<name>``; each prints a small table and its ratio last."""

from __future__ import annotations

import time

__all__ = ["in_fresh_process"]


def in_fresh_process(target, *args):
    """``target(*args, queue)`` in a fresh spawned process; returns what it put on the queue.

    A fresh process inherits no allocator state, threads or imported settings from the caller (the
    benchmarks compare our process setup with a library run as it comes).
    """
    import torch.multiprocessing as mp

    ctx = mp.get_context("spawn")
    q = ctx.SimpleQueue()
    p = ctx.Process(target=target, args=(*args, q))
    p.start()
    while p.is_alive() and q.empty():  # read before joining; a child that dies early leaves it empty
        time.sleep(0.05)
    out = None if q.empty() else q.get()
    p.join()
    if p.exitcode != 0 or out is None:
        raise RuntimeError(f"benchmark process {target.__name__}{args} failed with exit code {p.exitcode}")
    return out
