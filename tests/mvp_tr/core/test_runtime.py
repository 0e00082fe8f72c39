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


def test_fair_share_follows_the_other_load_and_gives_the_threads_back(monkeypatch):
    torch = pytest.importorskip("torch")
    monkeypatch.setenv("MVP_TR_FAIR_SHARE", "1")
    load = {"others": 2.0}
    monkeypatch.setattr(runtime, "other_runnable", lambda: load["others"])
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        with runtime.FairShare(every_s=0.0, cpus=2) as share:
            assert share.tick() == 1 and torch.get_num_threads() == 1    # another 2-thread job: one thread
            load["others"] = 0.4
            assert share.tick() == 2                                      # gone: the whole team again
            load["others"] = 7.0
            assert share.tick() == 1                                      # never below one
        assert torch.get_num_threads() == 2 and [t for _, t in share.changes] == [1, 2, 1]
        monkeypatch.setenv("MVP_TR_FAIR_SHARE", "0")
        with runtime.FairShare(every_s=0.0, cpus=2) as off:
            assert off.tick() == 2 and not off.changes                    # switched off: left alone
        torch.set_num_threads(1)
        monkeypatch.setenv("MVP_TR_FAIR_SHARE", "1")
        with runtime.FairShare(every_s=0.0, cpus=2) as one:
            load["others"] = 0.0
            assert one.tick() == 1                                        # never more than the block began with
    finally:
        torch.set_num_threads(before)


def test_other_runnable_sees_a_busy_process_beside_this_one():
    import subprocess
    import sys
    import time

    if runtime.other_runnable() is None:
        pytest.skip("no /proc/loadavg here: other_runnable reads Linux's procfs, so this runs on Linux only")
    idle = runtime.other_runnable(samples=10)
    busy = [subprocess.Popen([sys.executable, "-c", "import time\nt = time.time() + 3\nwhile time.time() < t: pass"])
            for _ in range(2)]
    try:
        time.sleep(0.5)
        loaded = runtime.other_runnable(samples=10)
    finally:
        for p in busy:
            p.wait()
    assert loaded >= idle + 1.5, (idle, loaded)  # both spinning processes are counted, this one is not
