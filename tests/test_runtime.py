"""mvp_tr.core.runtime: glibc keeps freed memory (fewer page faults, measured in fresh processes) and the
OpenMP oversubscription rule the pre-training engine warns with."""

import json
import platform
import subprocess
import sys
import textwrap

import pytest

from mvp_tr.core import runtime

_PROBE = textwrap.dedent("""
    import json, resource
    import torch
    from mvp_tr.core.runtime import keep_freed_memory
    applied = keep_freed_memory()
    a = torch.randn(16, 1024, 1024)  # 64 MiB, above glibc's largest mmap threshold (32 MiB)
    faults = []
    for _ in range(10):  # two 64 MiB temporaries per iteration, as a training step makes them
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        s = (a * 2).softmax(-1)
        del s
        faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
    print(json.dumps({"applied": applied, "faults": faults}))
""")


def _probe(keep: bool) -> dict:
    env = {"MVP_TR_KEEP_FREED_MEMORY": "1" if keep else "0", "PATH": "/usr/bin:/bin"}
    out = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="keep_freed_memory uses glibc's mallopt and "
                    "does nothing on other C libraries (musl, macOS); runs on a glibc Linux")
def test_freed_memory_is_reused_instead_of_faulted_in_again():
    kept, default = _probe(True), _probe(False)
    assert kept["applied"] is True and default["applied"] is False
    # glibc's default: every 64 MiB temporary is a fresh mmap whose pages all fault in again (16,384
    # faults with 4 KiB pages, ~32 where transparent huge pages are always on); kept: after a warm-up
    # the temporaries reuse freed heap memory
    assert min(default["faults"][-3:]) >= 16, default
    assert 20 * max(kept["faults"][-2:]) < min(default["faults"][-3:]), (kept, default)


def test_keep_freed_memory_is_idempotent():
    first = runtime.keep_freed_memory()
    assert runtime.keep_freed_memory() is first


@pytest.mark.parametrize("env, spins", [({}, True), ({"OMP_WAIT_POLICY": "passive"}, False),
                                        ({"OMP_WAIT_POLICY": "ACTIVE"}, True), ({"GOMP_SPINCOUNT": "0"}, False)])
def test_openmp_spins_reads_the_environment(env, spins):
    assert runtime.openmp_spins(env) is spins


def test_oversubscribed_counts_threads_and_loader_workers(monkeypatch):
    monkeypatch.delenv("OMP_WAIT_POLICY", raising=False)
    monkeypatch.delenv("GOMP_SPINCOUNT", raising=False)
    assert runtime.oversubscribed(2, 1, cpus=2)
    assert not runtime.oversubscribed(2, 0, cpus=2)  # no loader workers
    assert not runtime.oversubscribed(1, 1, cpus=2)  # one thread: no pool to spin
    assert not runtime.oversubscribed(8, 4, cpus=16)  # enough cores
    monkeypatch.setenv("OMP_WAIT_POLICY", "PASSIVE")
    assert not runtime.oversubscribed(2, 1, cpus=2)  # sleeping threads leave the cores to the workers
