"""Page faults of large temporaries with and without ``keep_freed_memory`` (glibc's allocator).

Each side runs in a fresh process (the setting is process-wide and one-way): a 64 MiB tensor is
scaled and soft-maxed ten times, as a training step makes such temporaries, and the minor page
faults of each iteration are counted. Under glibc's default every temporary is a fresh ``mmap``
whose pages fault in again; with freed memory kept, later iterations reuse heap memory.

Usage:
    python -m benchmarks.allocator
"""

from __future__ import annotations

import json
import platform
import subprocess
import sys
import textwrap

PROBE = textwrap.dedent("""
    import json, resource, time
    import torch
    from mvp_tr.core.runtime import keep_freed_memory
    applied = keep_freed_memory() if KEEP else False
    a = torch.randn(16, 1024, 1024)  # 64 MiB, above glibc's largest mmap threshold (32 MiB)
    faults, times = [], []
    for _ in range(10):
        before, t0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt, time.perf_counter()
        s = (a * 2).softmax(-1)
        del s
        times.append(time.perf_counter() - t0)
        faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
    print(json.dumps({"applied": applied, "faults": faults, "ms": [1e3 * t for t in times]}))
""")


def probe(keep: bool) -> dict:
    code = PROBE.replace("KEEP", "True" if keep else "False")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> dict:
    if platform.libc_ver()[0] != "glibc":
        raise SystemExit("keep_freed_memory uses glibc's mallopt: nothing to measure on this C library")
    default, kept = probe(False), probe(True)
    print(f"{platform.processor() or platform.machine()}, {platform.libc_ver()}")
    print(f"{'':<22} {'faults (last 3)':>16} {'ms (last 3)':>14}")
    for name, r in (("glibc default", default), ("keep_freed_memory", kept)):
        print(f"{name:<22} {sum(r['faults'][-3:]) / 3:>16.0f} {sum(r['ms'][-3:]) / 3:>14.1f}")
    ratio = (sum(default["ms"][-3:])) / max(sum(kept["ms"][-3:]), 1e-9)
    print(f"page faults per iteration: {sum(default['faults'][-3:]) / 3:.0f} default vs "
          f"{sum(kept['faults'][-3:]) / 3:.0f} kept (applied: {kept['applied']})")
    print(f"time per iteration, default / kept: {ratio:.2f}x")
    return {"default": default, "kept": kept, "ratio": ratio}


if __name__ == "__main__":
    main()
