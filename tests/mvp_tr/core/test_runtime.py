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


def test_resolve_device_auto_follows_cuda_and_bad_devices_are_user_errors(monkeypatch):
    import torch

    from mvp_tr.core.errors import UserError
    from mvp_tr.core.runtime import resolve_device

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto") == torch.device("cpu") and resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(UserError, match="0 visible CUDA device"):
        resolve_device("cuda")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    assert resolve_device("auto") == torch.device("cuda") and resolve_device("cuda:1") == torch.device("cuda:1")
    with pytest.raises(UserError, match="2 visible CUDA device"):
        resolve_device("cuda:2")
    with pytest.raises(UserError, match="unknown; use auto, cpu, cuda"):
        resolve_device("tpu")
