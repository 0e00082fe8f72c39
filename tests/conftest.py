"""Test-wide settings: offline hubs, headless MuJoCo, a per-session cache dir (never ~/.cache)."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # the suite spawns workers and subprocesses beside
# its own threads; the recipes keep libgomp's spinning default instead (mvp_tr/core/runtime.py)
os.environ["HF_HUB_OFFLINE"] = "1"
os.environ.setdefault("MVP_TR_FAIR_SHARE", "0")  # thread counts stay put in tests (results comparable bit for
# bit whatever else runs); tests/mvp_tr/core/test_runtime.py turns it on for FairShare's own tests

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
def private_cache(tmp_path, monkeypatch):
    """A fresh MVP_TR_HOME for one test (nothing cached: published weights are absent), hubs offline."""
    monkeypatch.setenv("MVP_TR_HOME", str(tmp_path / "cache"))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    return tmp_path / "cache"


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


class _OpensAFile:
    """Unpickling this object calls ``open(marker, "w")``: proof that a loader ran pickle code."""

    def __init__(self, marker: str):
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


class Malicious:
    """A malicious pickle payload for loader tests: embed ``payload`` in any pickle or torch file;
    ``fired`` says whether a loader executed it (it creates ``marker`` when unpickled)."""

    def __init__(self, marker):
        self.marker = marker
        self.payload = _OpensAFile(str(marker))

    @property
    def fired(self) -> bool:
        return self.marker.exists()


@pytest.fixture
def malicious(tmp_path) -> Malicious:
    """The suite's one malicious-pickle payload (:class:`Malicious`), its marker under ``tmp_path``."""
    return Malicious(tmp_path / "pwned")


@pytest.fixture
def image_folder():
    """The suite's one image-folder maker: ``image_folder(root, n=24, size=(40, 44), ext="png")``
    writes n random RGB images (fixed seed) into ``root`` and returns it."""
    import numpy as np
    from PIL import Image

    def make(root, n: int = 24, size=(40, 44), ext: str = "png"):
        rng = np.random.default_rng(0)
        root.mkdir(parents=True, exist_ok=True)
        for i in range(n):
            Image.fromarray(rng.integers(0, 255, (*size, 3), dtype=np.uint8)).save(root / f"{i:03d}.{ext}")
        return root

    return make
