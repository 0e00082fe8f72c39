"""Hub-hosted published weights go through ``huggingface_hub.hf_hub_download``, against a local fake Hub.

The fake Hub (an ``http.server`` thread on 127.0.0.1) answers the HEAD and GET of
``/{repo_id}/resolve/{revision}/{filename}`` the way the Hub answers for an LFS file (``X-Repo-Commit``,
a quoted sha256 ``ETag`` and ``X-Linked-Etag``, ``Content-Length``), refuses any other path, and keeps
every request it saw, so no test can pass without the library having asked it.
"""

from __future__ import annotations

import hashlib
import logging
import re
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest
import torch

from encoders import get_cfg
from encoders.weights import fetch_published, published_cache_path, published_provenance
from mvp_tr.core.checkpoint import CheckpointError, recorded_revision, recorded_sha256, save_state_dict_file

pytestmark = pytest.mark.usefixtures("private_cache")

COMMIT_A, COMMIT_B = "a" * 40, "b" * 40
TOKEN = "hf_fake_test_token"
_RESOLVE = re.compile(r"/(?P<repo>.+)/resolve/(?P<rev>[^/]+)/(?P<file>.+)")


class FakeHub(ThreadingHTTPServer):
    """Serves ``payload`` as ``repo_id``/``filename``; ``main`` resolves to ``commit``, a 40-hex
    revision to itself. ``requests`` holds ``(method, path, headers)`` of everything asked."""

    def __init__(self, repo_id: str, filename: str, payload: bytes, commit: str = COMMIT_A):
        super().__init__(("127.0.0.1", 0), _Handler)
        self.repo_id, self.filename, self.payload, self.commit = repo_id, filename, payload, commit
        self.requests: list[tuple[str, str, dict]] = []

    @property
    def endpoint(self) -> str:
        return f"http://127.0.0.1:{self.server_address[1]}"

    def paths(self, method: str | None = None, since: int = 0) -> list[str]:
        """Paths asked (by ``method``), from the ``since``-th request on."""
        return [p for m, p, _ in self.requests[since:] if method in (None, m)]


class _Handler(BaseHTTPRequestHandler):
    server: FakeHub

    def _answer(self, body: bool) -> None:
        hub = self.server
        hub.requests.append((self.command, self.path, {k.lower(): v for k, v in self.headers.items()}))
        m = _RESOLVE.fullmatch(self.path)
        rev = m and m["rev"]
        if not m or (m["repo"], m["file"]) != (hub.repo_id, hub.filename) or not (
                rev == "main" or re.fullmatch(r"[0-9a-f]{40}", rev)):
            self.send_response(404)
            self.send_header("X-Error-Code", "EntryNotFound")
            self.send_header("Content-Length", "0")
            self.end_headers()
            return
        data = hub.payload
        etag = f'"{hashlib.sha256(data).hexdigest()}"'  # an LFS file's etag is its sha256
        self.send_response(200)
        self.send_header("X-Repo-Commit", hub.commit if rev == "main" else rev)
        self.send_header("ETag", etag)
        self.send_header("X-Linked-Etag", etag)
        self.send_header("X-Linked-Size", str(len(data)))
        self.send_header("Content-Length", str(len(data)))
        self.send_header("Accept-Ranges", "bytes")
        self.end_headers()
        if body:
            self.wfile.write(data)

    def do_HEAD(self):  # noqa: N802 (http.server's names)
        self._answer(body=False)

    def do_GET(self):  # noqa: N802
        self._answer(body=True)

    def log_message(self, *args):
        pass


def _weights(seed: int) -> bytes:
    """A tiny real safetensors file."""
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as d:
        p = save_state_dict_file({"w": torch.randn(4, 4, generator=torch.Generator().manual_seed(seed))},
                                 Path(d) / "w.safetensors")
        return p.read_bytes()


@pytest.fixture
def cfg():
    c = get_cfg("imagenet")
    assert c.params["hf_hub"] and c.url.startswith("https://huggingface.co/")  # a real Hub entry
    return c


@pytest.fixture
def hub(cfg, tmp_path, monkeypatch):
    """The fake Hub, online: huggingface_hub pointed at it (HF_ENDPOINT), a private HF cache, a token."""
    import huggingface_hub.constants as hc

    server = FakeHub(cfg.params["hf_hub"], cfg.params["hf_file"], _weights(0))
    threading.Thread(target=server.serve_forever, daemon=True).start()
    monkeypatch.setenv("HF_ENDPOINT", server.endpoint)
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hf"))
    monkeypatch.setenv("HF_TOKEN", TOKEN)
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    monkeypatch.setattr(hc, "HF_HUB_OFFLINE", False)  # huggingface_hub read HF_HUB_OFFLINE=1 at import
    yield server
    server.shutdown()
    server.server_close()


def _go_offline(monkeypatch):
    import huggingface_hub.constants as hc

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setattr(hc, "HF_HUB_OFFLINE", True)


def _resolve(cfg, rev: str) -> str:
    return f"/{cfg.params['hf_hub']}/resolve/{rev}/{cfg.params['hf_file']}"


def test_first_download_records_sha256_and_commit_then_reuses_the_cache(cfg, hub, tmp_path, monkeypatch, caplog):
    caplog.set_level(logging.INFO, logger="encoders.weights")
    sha = hashlib.sha256(hub.payload).hexdigest()
    dest = fetch_published(cfg)
    assert dest == published_cache_path(cfg) and dest.read_bytes() == hub.payload
    # the library asked: HEAD then GET of main, with its own user agent and the HF_TOKEN
    assert hub.paths("HEAD") == [_resolve(cfg, "main")] and hub.paths("GET") == [_resolve(cfg, "main")]
    assert all("hf_hub/" in h.get("user-agent", "") and h.get("authorization") == f"Bearer {TOKEN}"
               for _, _, h in hub.requests)
    assert list((tmp_path / "hf").glob(f"models--*/snapshots/{COMMIT_A}/{cfg.params['hf_file']}"))  # the HF cache
    assert recorded_sha256(cfg.file) == sha and recorded_revision(cfg.file) == COMMIT_A
    assert f"recorded sha256 {sha}" in caplog.text
    assert published_provenance(cfg) == {"weights_file": str(dest), "hf_revision": COMMIT_A}  # -> results.json
    seen = len(hub.requests)
    assert fetch_published(cfg) == dest and len(hub.requests) == seen  # our cached copy: no request
    dest.unlink()
    assert fetch_published(cfg).read_bytes() == hub.payload and len(hub.requests) == seen  # the HF cache's
    # an empty HF cache: the re-download asks for the recorded commit, not the moving main branch
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hf2"))
    dest.unlink()
    hub.commit = COMMIT_B  # main has moved on
    assert fetch_published(cfg).read_bytes() == hub.payload
    assert hub.paths("GET", seen) == [_resolve(cfg, COMMIT_A)]
    assert set(hub.paths(since=seen)) == {_resolve(cfg, COMMIT_A)}
    assert recorded_revision(cfg.file) == COMMIT_A


def test_a_changed_file_on_the_server_is_refused_and_not_kept(cfg, hub, tmp_path, monkeypatch):
    good = hashlib.sha256(hub.payload).hexdigest()
    dest = fetch_published(cfg)
    dest.unlink()
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hf2"))
    hub.payload = _weights(1)  # same name, same commit, other bytes
    bad = hashlib.sha256(hub.payload).hexdigest()
    seen = len(hub.requests)
    with pytest.raises(CheckpointError) as e:
        fetch_published(cfg)
    assert hub.paths("GET", seen) == [_resolve(cfg, COMMIT_A)]  # it was really downloaded, then refused
    msg = str(e.value)
    assert cfg.file in msg and good[:16] in msg and bad[:16] in msg and msg.index(bad[:16]) < msg.index(good[:16])
    assert not dest.exists() and not list(dest.parent.glob(f".{dest.name}.*"))
    assert recorded_sha256(cfg.file) == good  # the recorded hash is not replaced


def test_pinned_sha256_and_revision_are_the_entrys(cfg, hub):
    pinned = cfg.replace(sha256="0" * 64, params={**cfg.params, "hf_revision": COMMIT_B})
    actual = hashlib.sha256(hub.payload).hexdigest()
    with pytest.raises(CheckpointError, match=rf"{re.escape(cfg.file)}.*sha256 {actual[:16]}.*expected 0{{16}}"):
        fetch_published(pinned)
    assert hub.paths("GET") == [_resolve(cfg, COMMIT_B)]  # the entry's commit, never main
    assert not published_cache_path(cfg).exists() and recorded_sha256(cfg.file) is None
    assert recorded_revision(cfg.file) is None
    ok = pinned.replace(sha256=actual)
    assert fetch_published(ok).read_bytes() == hub.payload and recorded_sha256(cfg.file) is None  # pinned: no record


def test_offline_uses_the_hf_cache_or_fails_in_one_line(cfg, hub, tmp_path, monkeypatch):
    dest = fetch_published(cfg)  # online: fills the HF cache
    dest.unlink()
    _go_offline(monkeypatch)
    seen = len(hub.requests)
    assert fetch_published(cfg).read_bytes() == hub.payload and len(hub.requests) == seen
    dest.unlink()
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "empty"))
    with pytest.raises(CheckpointError) as e:
        fetch_published(cfg)
    msg = str(e.value)
    assert "\n" not in msg and cfg.file in msg and str(dest) in msg and "downloads are off" in msg
    assert _resolve(cfg, COMMIT_A) in msg  # the URL, at the recorded commit
    assert len(hub.requests) == seen and not dest.exists()
