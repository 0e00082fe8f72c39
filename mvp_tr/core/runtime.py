"""Process-wide CPU settings that sit below torch: glibc's allocator and OpenMP's waiting threads.

Imports nothing heavy (no torch), so the recipes can apply it before torch loads OpenMP.

* :func:`keep_freed_memory` — glibc serves every allocation above its mmap threshold (which it
  raises to at most 32 MiB) with a fresh ``mmap`` and unmaps it again on ``free``, so a large
  temporary is page-faulted in, zero page by zero page, every time it is made. An MAE decoder makes
  eight 40 MB attention matrices (``[32, 16, 197, 197]`` bf16) per step. Keeping freed memory in the
  process (``mallopt``: no mmap, trim only above 1 GiB) measured, on this 2-core machine, softmax
  26.5 → 12.3 ms and ``q·kᵀ`` 15.8 → 10.1 ms on that shape, and a ViT-S MAE bf16 step 4.8 → 3.6 s.
* :func:`openmp_spins` — whether OpenMP's idle threads spin between parallel regions (libgomp's
  default: for a bounded spin count, then sleep) or sleep at once (``OMP_WAIT_POLICY=PASSIVE``).
  Spinning is what makes back-to-back ops cheap: a ViT-S MAE bf16 step ran at 10.5–13.0 img/s
  spinning and 7.1–8.8 img/s with PASSIVE, the sim MAE pre-training 140–212 vs 97–113 img/s. It
  is harmful only when other busy processes of the same job share the cores (a spinning pool
  starves a DataLoader worker: the sim MAE pre-training with one worker dropped to 23–34 img/s),
  so the engine warns about that combination (see :func:`oversubscribed`).
* :class:`FairShare` — torch's intra-op threads follow the machine's other load while a long loop
  runs: with another busy job on the cores, a team of threads that meets at a barrier every op
  waits for a member the scheduler has parked (spinning, with libgomp's default), so it runs at a
  small fraction of its share; one thread runs at its share. The loops that use every thread (MAE
  pre-training, end-to-end BC, feature caching) call ``tick()`` every step; it looks at the load
  (:func:`other_runnable`) at most every few seconds and sets ``cpus - others`` threads (at least 1,
  at most what the loop started with), back to the full team once the other job is gone.
* :func:`torch_state` — torch's own process-wide settings (threads, deterministic algorithms,
  denormal flushing, RNG seeding) for the length of a block: library functions that need them
  use it, so the previous values are back when they return or raise.

Example:
    >>> from mvp_tr.core.runtime import keep_freed_memory
    >>> keep_freed_memory() in (True, False)
    True
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import sys
import time

__all__ = ["resolve_device", "start_workers", "apply_process_settings", "keep_freed_memory", "openmp_spins", "oversubscribed", "torch_state", "flush_denormal",
           "usable_cpus", "other_runnable", "FairShare"]

# glibc <malloc.h>
_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4

_kept: bool | None = None


def resolve_device(device: str = "auto"):
    """``"auto"`` -> ``cuda`` when a CUDA device is visible, else ``cpu``; ``"cpu"``, ``"cuda"`` and
    ``"cuda:k"`` as given, checked. The one place the recipes' ``device=`` option is read.

    Raises:
        UserError: an unknown device, or CUDA asked for where none is visible (before any work).

    Example:
        >>> resolve_device("cpu")
        device(type='cpu')
    """
    import torch

    from mvp_tr.core.errors import UserError

    text = str(device)
    if text == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(text)
    except (RuntimeError, ValueError):
        dev = None
    if dev is None or dev.type not in ("cpu", "cuda"):
        raise UserError(f"device={device!r} is unknown; use auto, cpu, cuda or cuda:<index>")
    if dev.type == "cuda":
        n = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if n == 0 or (dev.index is not None and dev.index >= n):
            raise UserError(f"device={device!r} asked for, but this machine has {n} visible CUDA device(s); "
                            "use device=cpu (or device=auto)")
    return dev


def keep_freed_memory(trim_threshold: int = 1 << 30) -> bool:
    """Make glibc keep freed memory for reuse instead of unmapping it (idempotent, process-wide).

    Sets ``M_MMAP_MAX=0`` (large blocks come from the heap, where a freed block is reused by the
    next allocation of its size) and ``M_TRIM_THRESHOLD=trim_threshold`` (free memory at the top
    of the heap is returned to the system only above this many bytes). The environment variable
    ``MVP_TR_KEEP_FREED_MEMORY=0`` turns it off.

    Returns:
        True when applied (now or before); False off glibc (macOS, musl) or when disabled.
    """
    global _kept
    if not 0 <= int(trim_threshold) < 2**31:
        raise ValueError(f"trim_threshold={trim_threshold} must be in [0, 2**31) (a C int)")
    if _kept is not None:
        return _kept
    _kept = False
    if os.environ.get("MVP_TR_KEEP_FREED_MEMORY", "1") == "0" or not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None)  # the libc this process already runs on
    except OSError:
        return False
    if not hasattr(libc, "gnu_get_libc_version"):  # glibc only (musl's mallopt does nothing)
        return False
    mallopt = libc.mallopt
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    _kept = bool(mallopt(_M_MMAP_MAX, 0)) and bool(mallopt(_M_TRIM_THRESHOLD, int(trim_threshold)))
    return _kept


def openmp_spins(environ=None) -> bool:
    """Whether OpenMP threads spin while idle under ``environ`` (default: the current environment):
    anything but ``OMP_WAIT_POLICY=PASSIVE`` or ``GOMP_SPINCOUNT=0``. libgomp reads these once, when
    torch loads it, so this answers for the running process only if they were not changed since."""
    env = os.environ if environ is None else environ
    return env.get("OMP_WAIT_POLICY", "").strip().upper() != "PASSIVE" and env.get("GOMP_SPINCOUNT", "").strip() != "0"


def usable_cpus() -> int:
    """CPUs this process may run on (its affinity mask where the OS has one, else ``os.cpu_count()``)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def oversubscribed(threads: int, helpers: int, cpus: int | None = None) -> bool:
    """True when ``threads`` spinning OpenMP threads plus ``helpers`` busy processes (DataLoader
    workers) outnumber ``cpus`` (default :func:`usable_cpus`), i.e. the spinning steals their cores.
    Counts one process: DDP ranks on the same machine each check their own share."""
    cpus = usable_cpus() if cpus is None else cpus
    return helpers > 0 and threads > 1 and openmp_spins() and threads + helpers > cpus


def _own_runnable() -> int:
    """Threads of this process that are running or runnable now (``/proc/self/task/*/stat`` state R)."""
    n = 0
    try:
        tasks = os.listdir("/proc/self/task")
    except OSError:
        return 1
    for tid in tasks:
        try:
            with open(f"/proc/self/task/{tid}/stat") as f:
                n += f.read().rpartition(")")[2].split()[0] == "R"
        except (OSError, IndexError):
            continue
    return max(n, 1)  # the thread reading this is running


def other_runnable(samples: int = 5, gap_s: float = 0.01) -> float | None:
    """How many threads of *other* processes are running or waiting for a CPU now: the kernel's
    runnable count (``/proc/loadavg``'s ``R/T`` field) minus this process's own, averaged over a few
    samples ``gap_s`` apart. None where ``/proc/loadavg`` cannot be read (not Linux).

    Example:
        >>> other = other_runnable()
        >>> other is None or other >= 0
        True
    """
    total = 0.0
    for i in range(samples):
        try:
            with open("/proc/loadavg") as f:
                running = int(f.read().split()[3].partition("/")[0])
        except (OSError, IndexError, ValueError):
            return None
        total += max(0, running - _own_runnable())
        if i + 1 < samples:
            time.sleep(gap_s)
    return total / samples


class FairShare:
    """Keep torch's intra-op threads at this process's fair share of the CPUs while a loop runs.

    ``with FairShare() as share:`` then ``share.tick()`` every step: at most every ``every_s``
    seconds it reads :func:`other_runnable` and sets ``min(start, max(1, cpus - round(others)))``
    threads, where ``start`` is the thread count the block began with; on exit that count is back.
    ``MVP_TR_FAIR_SHARE=0`` turns it off (the thread count stays as it is).

    Example:
        >>> import torch
        >>> before = torch.get_num_threads()
        >>> with FairShare(every_s=0.0) as share:
        ...     threads = share.tick()
        ...     1 <= threads == torch.get_num_threads() <= before
        True
        >>> torch.get_num_threads() == before
        True
    """

    def __init__(self, every_s: float = 5.0, cpus: int | None = None):
        self.every_s, self.cpus = every_s, cpus or usable_cpus()
        self.enabled = os.environ.get("MVP_TR_FAIR_SHARE", "1").strip().lower() not in ("0", "false", "no")
        self.start = self.last = self._torch = None
        self.changes: list[tuple[float, int]] = []  # (seconds into the block, threads) at every change

    def __enter__(self) -> "FairShare":
        import torch

        self._torch = torch  # imported once here, not on every tick of the loop
        self.start, self.t0, self.last = torch.get_num_threads(), time.perf_counter(), float("-inf")
        return self

    def tick(self) -> int:
        """Adjust the threads if ``every_s`` has passed since the last look; returns the thread count."""
        if self._torch is None:
            raise RuntimeError("FairShare.tick() runs inside its block: with FairShare() as share: share.tick()")
        torch = self._torch
        now = time.perf_counter()
        if not self.enabled or self.start is None or self.start <= 1 or now - self.last < self.every_s:
            return torch.get_num_threads()
        self.last = now
        others = other_runnable()
        if others is None:
            return torch.get_num_threads()
        want = min(self.start, max(1, self.cpus - int(others + 0.5)))
        if want != torch.get_num_threads():
            torch.set_num_threads(want)
            self.changes.append((round(now - self.t0, 1), want))
        return want

    def __exit__(self, *exc) -> None:
        import torch

        if self.start is not None and torch.get_num_threads() != self.start:
            torch.set_num_threads(self.start)


def start_workers(env):
    """Start a batched env's worker processes with Ctrl-C ignored in them, and return the env.

    A terminal's Ctrl-C goes to every process of the foreground group. Workers started while the
    parent ignores it inherit that (Python then installs no handler of its own), so only the parent
    sees it: it unwinds, closes the env and ends them, instead of each worker printing a traceback
    from wherever it was. The cost: a Ctrl-C in the seconds the workers take to start is lost
    (a worker's disposition can only be inherited, and only as "ignore"); press it again.
    """
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        env.start()
        return env
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        env.start()
    finally:
        signal.signal(signal.SIGINT, old)
    return env


def apply_process_settings() -> dict:
    """Apply the recipes' process settings once and describe the process they run in.

    Called by the recipes' entry points only (never at import, never by library code):
    :func:`keep_freed_memory`. Returns what a run's log shows: the allocator setting, OpenMP's
    wait policy, the usable CPUs and ``MUJOCO_GL``.

    Example:
        >>> sorted(apply_process_settings())
        ['MUJOCO_GL', 'cpus', 'keep_freed_memory', 'openmp_spins']
    """
    return {"keep_freed_memory": keep_freed_memory(), "openmp_spins": openmp_spins(), "cpus": usable_cpus(),
            "MUJOCO_GL": os.environ.get("MUJOCO_GL")}


@contextlib.contextmanager
def torch_state(*, threads: int | None = None, deterministic: bool | None = None,
                flush_denormal: bool | None = None, seed: int | None = None):
    """Change torch's process-wide settings inside the block; the previous ones are back on exit,
    after an exception too. ``None`` leaves a setting as it is (and does not restore it).

    Args:
        threads: ``torch.set_num_threads``.
        deterministic: ``torch.use_deterministic_algorithms`` (its ``warn_only`` flag is restored too).
        flush_denormal: ``torch.set_flush_denormal`` for the calling thread.
        seed: ``torch.manual_seed(seed)``; on exit the torch CPU, CUDA (where initialised), Python
            ``random`` and numpy RNG states are put back, so the block may reseed any of them.

    Example:
        >>> import torch
        >>> before = torch.get_num_threads()
        >>> with torch_state(threads=1, seed=0):
        ...     x = torch.rand(2)
        >>> torch.get_num_threads() == before
        True
    """
    import random

    import numpy as np
    import torch

    with contextlib.ExitStack() as undo:
        if threads is not None:
            undo.callback(torch.set_num_threads, torch.get_num_threads())
            torch.set_num_threads(threads)
        if deterministic is not None:
            undo.callback(torch.use_deterministic_algorithms, torch.are_deterministic_algorithms_enabled(),
                          warn_only=torch.is_deterministic_algorithms_warn_only_enabled())
            torch.use_deterministic_algorithms(deterministic)
        if flush_denormal is not None:
            undo.callback(torch.set_flush_denormal, _flushes_denormals())
            torch.set_flush_denormal(flush_denormal)
        if seed is not None:
            undo.callback(random.setstate, random.getstate())
            undo.callback(np.random.set_state, np.random.get_state())
            undo.callback(torch.set_rng_state, torch.get_rng_state())
            if torch.cuda.is_initialized():
                undo.callback(torch.cuda.set_rng_state_all, torch.cuda.get_rng_state_all())
            else:  # CUDA seeds itself on first use from the CPU seed: the next user finds it so again
                undo.callback(_reseed_cuda_if_initialised, torch.initial_seed())
            torch.manual_seed(seed)
        yield


def flush_denormal():
    """Flush denormal floats to zero inside the block (CPU maths on denormals is ~100x slower); the
    previous mode is back after it. Example: ``with flush_denormal(): policy(td)``."""
    return torch_state(flush_denormal=True)


def _flushes_denormals() -> bool:
    """Whether this thread flushes denormal floats to zero (torch can set the mode, not read it)."""
    import torch

    return bool(torch.tensor([1e-40]).mul(1.0).item() == 0.0)  # 1e-40 is denormal in float32


def _reseed_cuda_if_initialised(seed: int) -> None:
    import torch

    if torch.cuda.is_initialized():
        torch.cuda.manual_seed_all(seed)
