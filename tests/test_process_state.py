"""No hidden process state: importing the project changes nothing global but the one MUJOCO_GL
default, and library calls that must touch global state put it back."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from tests import ROOT


_IMPORT_ALL = textwrap.dedent("""
    import importlib, json, os, pkgutil, sys
    # the dependencies first: what they set on import (tensordict, torch's inductor, pygame's prompt)
    # is theirs; the snapshot then measures what importing the project adds
    import matplotlib, torch, tensordict, torchrl, torchrl.envs, torchrl.collectors, torchrl.objectives, timm
    import open_clip, gymnasium, hydra, PIL.Image, safetensors, torch._inductor.config
    before = {"env": dict(os.environ), "threads": torch.get_num_threads(), "interop": torch.get_num_interop_threads(),
              "backend": matplotlib.get_backend(), "deterministic": torch.are_deterministic_algorithms_enabled(),
              "rng": torch.get_rng_state().sum().item(), "start": __import__("multiprocessing").get_start_method(True)}
    names = []
    for package in ("mvp_tr", "encoders", "tasks", "recipes"):
        pkg = importlib.import_module(package)
        for info in pkgutil.walk_packages(pkg.__path__, prefix=package + "."):
            if not info.name.endswith("__main__"):
                importlib.import_module(info.name)
                names.append(info.name)
    from mvp_tr.core import runtime
    after = {"env": dict(os.environ), "threads": torch.get_num_threads(), "interop": torch.get_num_interop_threads(),
             "backend": matplotlib.get_backend(), "deterministic": torch.are_deterministic_algorithms_enabled(),
             "rng": torch.get_rng_state().sum().item(), "start": __import__("multiprocessing").get_start_method(True)}
    print(json.dumps({"before": before, "after": after, "modules": len(names), "allocator": runtime._kept}))
""")


def test_importing_every_module_changes_no_process_state():
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "OMP_WAIT_POLICY")}
    out = subprocess.run([sys.executable, "-c", _IMPORT_ALL], cwd=ROOT, env=env, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r["modules"] > 40
    before, after = r["before"], r["after"]
    added = {k: v for k, v in after["env"].items() if before["env"].get(k) != v}
    assert added == {"MUJOCO_GL": "egl"}  # the one documented default (mvp_tr/core/__init__.py)
    assert not set(before["env"]) - set(after["env"])
    for key in ("threads", "interop", "backend", "deterministic", "rng"):
        assert after[key] == before[key], key
    assert r["allocator"] is None  # keep_freed_memory() was never applied by an import


def test_the_user_choice_of_mujoco_gl_wins():
    env = {**os.environ, "MUJOCO_GL": "osmesa"}
    code = "import tasks, os; print(os.environ['MUJOCO_GL'])"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert out.stdout.strip().splitlines()[-1] == "osmesa"


def test_plot_success_leaves_matplotlib_alone(tmp_path):
    import matplotlib
    import matplotlib.pyplot as plt

    from mvp_tr.reports.run import plot_success

    backend, figures = matplotlib.get_backend(), plt.get_fignums()
    results = {"task": "reach_block", "demos": 2, "variations": 2,
               "encoders": {"a": {"success_rate": 0.5, "ci95": [0.1, 0.9]}}}
    path = plot_success(results, tmp_path)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert matplotlib.get_backend() == backend and plt.get_fignums() == figures
