"""mvp_tr.core.runtime: keeping freed memory is idempotent and the OpenMP oversubscription rule the
pre-training engine warns with. (Its page-fault effect is measured by ``python -m benchmarks.allocator``.)"""

import pytest

from mvp_tr.core import runtime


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
