"""Two jobs on one machine wanting the same thing at once: the second waits (one ``[wait]`` line naming
the first's pid), then reuses what the first made instead of failing or doing the work again.

Each test runs real processes and synchronises them with marker files, never with sleeps: process A
is held at a gate (inside the locked work) until process B has printed its ``[wait]`` line, so the
overlap is certain whatever the machine's load.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import textwrap
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest
import torch

from mvp_tr.data import EpisodeDataset, EpisodeWriter, collect_demos
from mvp_tr.testing import FakeReachEnv, fake_expert
from tests import ROOT

TIMEOUT = 120.0   # a child's whole run
SIGNAL = 60.0     # a child reaching a marker (start-up included, on a loaded machine)

# a gate the child waits at, inside the locked work, until the test creates the file `go`
GATE = textwrap.dedent("""
    import time
    from pathlib import Path
    def gate(go):
        deadline = time.monotonic() + 120
        while not Path(go).exists():
            if time.monotonic() > deadline:
                raise SystemExit(f"gate {go} never opened")
            time.sleep(0.01)
""")


class Job:
    """``python -c script *args`` with this checkout importable; stdout and stderr go to files."""

    def __init__(self, tmp: Path, name: str, script: str, *args):
        self.name = name
        self.out, self.err = tmp / f"{name}.out", tmp / f"{name}.err"
        env = {**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}",
               "OMP_NUM_THREADS": "1"}
        with open(self.out, "w") as out, open(self.err, "w") as err:
            self.proc = subprocess.Popen([sys.executable, "-c", GATE + textwrap.dedent(script), *map(str, args)],
                                         env=env, stdout=out, stderr=err)
        self.pid = self.proc.pid

    def stderr(self) -> str:
        return self.err.read_text()

    def tail(self) -> str:
        return (f"--- {self.name} stdout:\n{self.out.read_text()[-2000:]}\n"
                f"--- {self.name} stderr:\n{self.stderr()[-3000:]}")

    def result(self) -> dict:
        """Wait for a clean exit; the JSON of the last stdout line."""
        try:
            rc = self.proc.wait(timeout=TIMEOUT)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            pytest.fail(f"{self.name} did not finish in {TIMEOUT:.0f} s\n{self.tail()}")
        assert rc == 0, f"{self.name} exited {rc}\n{self.tail()}"
        return json.loads(self.out.read_text().strip().splitlines()[-1])

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


def wait_for(cond, jobs, what: str) -> None:
    """Poll ``cond()`` until true; fail (with the children's output) if a child exits or time runs out."""
    deadline = time.monotonic() + SIGNAL
    while not cond():
        for j in jobs:
            if j.proc.poll() is not None:
                pytest.fail(f"{j.name} exited ({j.proc.returncode}) before {what}\n"
                            + "\n".join(x.tail() for x in jobs))
        if time.monotonic() > deadline:
            pytest.fail(f"no {what} in {SIGNAL:.0f} s\n" + "\n".join(x.tail() for x in jobs))
        time.sleep(0.02)


@pytest.fixture
def jobs():
    started: list[Job] = []
    yield started
    for j in started:
        j.kill()


def wait_lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.startswith("[wait]")]


# ----------------------------------------------------------------------------- demos
COLLECT = """
    import json, os, sys
    from mvp_tr.data import collect_demos
    from mvp_tr.testing import FakeReachEnv, fake_expert
    root, go, n, seed = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
    env = FakeReachEnv(image_size=8, seed=seed)
    expert = fake_expert(env)
    def policy(td):
        if env.resets >= 2:          # episode 0 is published: hold the folder until the test says go
            gate(go)
        return expert(td)
    ds = collect_demos(env, policy, root, n, progress=False)
    print(json.dumps({"fingerprints": ds.episode_fingerprints, "attempts": ds.meta["attempts"]}))
"""


def test_second_collector_waits_then_reuses_the_first_ones_episodes(tmp_path, jobs):
    """Before: collect_demos opened its EpisodeWriter without waiting, so a second job collecting into
    the same folder died with RuntimeError("another process is writing to ...")."""
    root, go, open_gate = tmp_path / "demos", tmp_path / "go", tmp_path / "open"
    open_gate.touch()                                    # B's own gate never closes (it should not collect)
    a = Job(tmp_path, "A", COLLECT, root, go, 4, 0)
    jobs.append(a)
    wait_for(lambda: (root / "episode_000000" / "manifest.json").is_file(), [a], "first episode from A")
    b = Job(tmp_path, "B", COLLECT, root, open_gate, 4, 1)   # another env seed: its own episodes would differ
    jobs.append(b)
    wait_for(lambda: wait_lines(b.stderr()), [a, b], "[wait] line from B")
    assert len(list(root.glob("episode_*"))) == 1        # A is still at its gate, holding the folder
    go.touch()
    ra, rb = a.result(), b.result()

    lines = wait_lines(b.stderr())
    assert lines[0] == (f"[wait] another process (pid {a.pid}) is writing episodes into {root}; waiting for it to "
                        "finish, then reusing what it made (Ctrl-C to stop)"), b.stderr()
    assert len(lines) == 2 and lines[1].startswith("[wait] done after ") and lines[1].endswith(" s")
    assert not wait_lines(a.stderr())
    assert len(ra["fingerprints"]) == 4 and rb["fingerprints"] == ra["fingerprints"]   # B's dataset is A's
    assert rb["attempts"] == ra["attempts"] >= 4                                         # B ran no rollout
    meta = json.loads((root / "meta.json").read_text())
    assert meta["attempts"] == ra["attempts"] and meta["num_episodes"] == 4
    assert EpisodeDataset(root).episode_fingerprints == ra["fingerprints"]


HOLD_WRITER = """
    import sys
    from pathlib import Path
    from mvp_tr.data import EpisodeWriter
    root, ready, go = sys.argv[1], Path(sys.argv[2]), sys.argv[3]
    with EpisodeWriter(root, meta={"task": "fake"}):
        ready.write_text("holding")
        gate(go)
    print("{}")
"""


def test_writer_without_wait_still_refuses_a_held_folder_at_once(tmp_path, jobs):
    """wait=False stays the default: a second writer on a held folder raises at once naming the holder's
    pid (it must not start waiting, which would hang a script that expects the error)."""
    root, ready, go = tmp_path / "demos", tmp_path / "ready", tmp_path / "go"
    a = Job(tmp_path, "A", HOLD_WRITER, root, ready, go)
    jobs.append(a)
    wait_for(ready.exists, [a], "A holding the writer")
    t0 = time.monotonic()
    with pytest.raises(RuntimeError, match=re.escape(f"another process is writing to {root} (pid {a.pid})")):
        EpisodeWriter(root)
    assert time.monotonic() - t0 < 5.0
    go.touch()
    a.result()
    env = FakeReachEnv(image_size=8)
    with EpisodeWriter(root) as w:                     # free again once the holder is gone
        assert w.add(env.rollout(10, fake_expert(env), break_when_any_done=True)) == 0


# ----------------------------------------------------------------------------- feature cache
ENCODE = """
    import json, sys
    from pathlib import Path
    import torch
    from mvp_tr.core import keys as K
    from mvp_tr.data import EpisodeDataset, cached_features
    from mvp_tr.testing import FakeEncoder
    root, cache, out, mark, go = sys.argv[1:6]

    class Gated(FakeEncoder):       # same name, seed and fingerprint as FakeEncoder: the same cache entry
        def forward(self, images):
            if mark != "-" and self.calls == 0:      # A: hold episode 0's lock until the test says go
                Path(mark).write_text("encoding")
                gate(go)
            return super().forward(images)

    enc = Gated(embed_dim=4, delay=0.01)
    td = cached_features(EpisodeDataset(root), enc, cache_root=cache, batch_size=2, progress=False)
    fk = K.feature_key("wrist")
    torch.save({"root": td[fk], "next": td[K.next_key(fk)]}, out)
    print(json.dumps({"frames": enc.frames, "calls": enc.calls}))
"""


def test_two_jobs_encode_each_episode_once_in_total(tmp_path, jobs):
    """Before: concurrent callers never waited on each other, so B encoded every episode whose file was
    not there yet (all of them while A was busy): each episode was encoded twice in total."""
    env = FakeReachEnv(image_size=8)
    ds = collect_demos(env, fake_expert(env), tmp_path / "demos", 4, progress=False, seed=0)
    cache, mark, go = tmp_path / "cache", tmp_path / "mark", tmp_path / "go"
    a = Job(tmp_path, "A", ENCODE, ds.root, cache, tmp_path / "a.pt", mark, go)
    jobs.append(a)
    wait_for(mark.exists, [a], "A encoding episode 0")
    b = Job(tmp_path, "B", ENCODE, ds.root, cache, tmp_path / "b.pt", "-", "-")
    jobs.append(b)
    wait_for(lambda: wait_lines(b.stderr()), [a, b], "[wait] line from B")
    go.touch()
    ra, rb = a.result(), b.result()

    per_episode = [T + 1 for T in ds.lengths]                 # T+1 frames encoded per episode
    assert ra["frames"] + rb["frames"] == ds.num_frames + len(ds) == sum(per_episode)
    assert ra["frames"] == per_episode[0]                     # A: episode 0 only (B did the rest meanwhile)
    assert rb["frames"] == sum(per_episode[1:])
    lines = wait_lines(b.stderr())
    assert lines[0].startswith(f"[wait] another process (pid {a.pid}) is encoding episode 0 of {ds.root} "
                               "with fake_pool; waiting for it to finish"), lines
    fa, fb = torch.load(tmp_path / "a.pt", weights_only=True), torch.load(tmp_path / "b.pt", weights_only=True)
    assert fa["root"].shape == (ds.num_frames, 4)
    assert torch.equal(fa["root"], fb["root"]) and torch.equal(fa["next"], fb["next"])
    (entry,) = [p for p in cache.iterdir() if p.is_dir()]
    assert len(list(entry.glob("ep-*.safetensors"))) == len(ds) and not list(entry.glob(".tmp-*"))


# ----------------------------------------------------------------------------- sim MAE
BUILD = """
    import json, sys
    from pathlib import Path
    if __name__ == "__main__":
        import mvp_tr.mae.engine as engine
        from mvp_tr.mae.sim import mae_sim_info, mae_sim_path
        from mvp_tr.mae.data import DataConfig
        from mvp_tr.mae.engine import PretrainConfig
        from mvp_tr.mae.model import MAEConfig
        mark, go = sys.argv[1:3]
        real, calls = engine.pretrain, []

        def gated(cfg, run_dir, *a, **k):        # A: hold the build's lock until the test says go
            calls.append(str(run_dir))
            if mark != "-":
                Path(mark).write_text(str(run_dir))
                gate(go)
            return real(cfg, run_dir, *a, **k)

        engine.pretrain = gated
        tiny = PretrainConfig(model=MAEConfig(arch="custom", img_size=32, patch_size=8, embed_dim=32, depth=1,
                                              num_heads=2, decoder_embed_dim=32, decoder_depth=1, decoder_num_heads=2),
                              data=DataConfig(sim_frames=8, sim_size=32, num_workers=0), epochs=1, batch_size=4,
                              amp="fp32", logger="none", progress=False, vis_images=0)
        path = mae_sim_path(cfg=tiny, progress=False)
        print(json.dumps({"path": str(path), "pretrain_calls": len(calls),
                          "finished": mae_sim_info(path, tiny)["finished"]}))
"""


def test_two_jobs_build_the_sim_mae_once(tmp_path, jobs, private_cache):
    """The build is serialised on ``.<stem>.lock``: B waits, saying so, and returns A's finished file
    without pre-training. Before: a bare flock and not a word, so the second job looked hung for the
    whole build (no ``[wait]`` line: this test times out waiting for it)."""
    mark, go = tmp_path / "mark", tmp_path / "go"
    a = Job(tmp_path, "A", BUILD, mark, go)
    jobs.append(a)
    wait_for(mark.exists, [a], "A starting the build")
    b = Job(tmp_path, "B", BUILD, "-", "-")
    jobs.append(b)
    wait_for(lambda: wait_lines(b.stderr()), [a, b], "[wait] line from B")
    go.touch()
    ra, rb = a.result(), b.result()

    assert ra["path"] == rb["path"] and ra["finished"] and rb["finished"]
    assert ra["pretrain_calls"] == 1 and rb["pretrain_calls"] == 0        # exactly one build
    path = Path(ra["path"])
    assert path.parent == private_cache / "pretrained" and path.is_file() and path.with_suffix(".safetensors").is_file()
    assert [p.name for p in path.parent.glob("run_*")] == [f"run_{path.stem}"]
    assert wait_lines(b.stderr())[0].startswith(f"[wait] another process (pid {a.pid}) is building the sim "
                                                f"MAE {path.name}; waiting for it to finish")
    assert not list(path.parent.glob(".*.tmp"))


RENDER = """
    import json, sys
    from pathlib import Path
    if __name__ == "__main__":
        import tasks
        from mvp_tr.mae.sim_frames import render_sim_frames
        out, mark, go = sys.argv[1:4]
        real, frames = tasks.random_scene_renderer, []

        def gated(size, seed):                   # A: hold the folder's lock until the test says go
            r = real(size, seed)
            frame = r.frame
            def counted(i):
                frames.append(i)
                return frame(i)
            r.frame = counted
            if mark != "-":
                Path(mark).write_text("rendering")
                gate(go)
            return r

        tasks.random_scene_renderer = gated
        folder = render_sim_frames(n=6, size=32, out_dir=out, progress=False)
        print(json.dumps({"folder": str(folder), "rendered": frames}))
"""


def test_two_jobs_render_the_sim_frames_once(tmp_path, jobs):
    """render_sim_frames serialises on ``<folder>/.lock`` with the ``[wait]`` line; the waiter finds
    every frame done and renders none. Before: a bare flock, silent (no ``[wait]`` line)."""
    out, mark, go = tmp_path / "frames", tmp_path / "mark", tmp_path / "go"
    a = Job(tmp_path, "A", RENDER, out, mark, go)
    jobs.append(a)
    wait_for(mark.exists, [a], "A starting to render")
    b = Job(tmp_path, "B", RENDER, out, "-", "-")
    jobs.append(b)
    wait_for(lambda: wait_lines(b.stderr()), [a, b], "[wait] line from B")
    go.touch()
    ra, rb = a.result(), b.result()

    assert ra["folder"] == rb["folder"] == str(out)
    assert ra["rendered"] == list(range(6)) and rb["rendered"] == []
    assert len(list(out.rglob("*.jpg"))) == 6
    first = wait_lines(b.stderr())[0]
    assert first.startswith(f"[wait] another process (pid {a.pid}) is rendering the sim frames {out}"), first
