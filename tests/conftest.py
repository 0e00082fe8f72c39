"""Test-wide settings: offline hubs, headless MuJoCo, a per-session cache dir (never ~/.cache)."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # the suite spawns workers and subprocesses beside
# its own threads; the recipes keep libgomp's spinning default instead (mvp_tr/core/runtime.py)
os.environ["HF_HUB_OFFLINE"] = "1"

import pytest  # noqa: E402


@pytest.fixture(autouse=True, scope="session")
def _isolated_cache(tmp_path_factory):
    """Point MVP_TR_HOME at a temporary folder so tests never touch the user's cache."""
    old = os.environ.get("MVP_TR_HOME")
    os.environ["MVP_TR_HOME"] = str(tmp_path_factory.mktemp("mvp_tr_home"))
    yield
    if old is None:
        os.environ.pop("MVP_TR_HOME", None)
    else:
        os.environ["MVP_TR_HOME"] = old


@pytest.fixture
def no_network(monkeypatch):
    """Record (and refuse) every outgoing connection: a test asserts the list stays empty."""
    import socket

    attempts = []

    def refuse(self, address, *args, **kwargs):
        attempts.append(address)
        raise OSError(f"test: network disabled (connect to {address!r})")

    def resolve(host, *args, **kwargs):
        attempts.append(host)
        raise socket.gaierror(f"test: network disabled (resolve {host!r})")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket.socket, "connect_ex", refuse)
    monkeypatch.setattr(socket, "getaddrinfo", resolve)
    return attempts
