"""The test suite; its folders mirror the packages (tests/tasks/ tests tasks/, ...); shared fakes in conftest.py."""

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]  # the repository root


def sigkill_when(script: str, *args, ready, what: str, timeout: float = 90.0) -> int:
    """Run ``python -c script *args`` (this checkout importable), SIGKILL it once ``ready()`` is true.

    The fault-injection tests' one way to kill a process mid-work. Fails the test if the child
    exits first (with its output) or ``ready()`` stays false for ``timeout`` s; returns the exit code.
    """
    import os
    import signal
    import subprocess
    import sys
    import time

    import pytest

    env = {**os.environ, "PYTHONPATH": f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    proc = subprocess.Popen([sys.executable, "-c", script, *map(str, args)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + timeout
        while not ready():
            if proc.poll() is not None:
                pytest.fail(f"the child exited before {what} ({proc.returncode}): {proc.stdout.read().decode()[-2000:]}")
            if time.monotonic() > deadline:
                pytest.fail(f"the child never reached {what} in {timeout:.0f} s")
            time.sleep(0.01)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return proc.returncode
