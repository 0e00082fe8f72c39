"""The one robot contract (tasks.real.base.Robot) and the registry recipes.deploy, recipes.record and teleop use.

A new robot is a config, a Robot subclass, a fake of its vendor surface and one register_robot call: the toy
two-joint robot below is exactly that, and goes through the same paths as the xArm7 and the Allegro hand.
"""

from __future__ import annotations

import dataclasses
import threading

import numpy as np
import pytest
from torchrl.envs.utils import check_env_specs

from mvp_tr.core.errors import UserError
from mvp_tr.deploy.loop import stop_robot
from tasks.real.base import (Robot, list_robots, make_robot_env, register_robot, robot_core, robot_spec,
                             unregister_robot)
from tasks.real.teleop import check_device, make_teleop
from tasks.real.teleop_devices import KeyboardTeleop
from tasks.safety import JointSafetyLayer
from tasks.sim.core import Variations


# ---- a new robot: its config, its fake, its class, its builder ------------------------------------------
@dataclasses.dataclass
class ToyConfig:
    cameras: tuple[str, ...] = ()  # the toy runs on its joints alone
    image_size: int = 32
    max_steps: int | None = None
    port: str = "/dev/ttyTOY0"
    max_delta: float = 0.1


class FakeToyBus:
    """The toy's vendor surface: two joints that go where they are told, one lock, a stop bit."""

    def __init__(self, port: str):
        self.port, self.q, self.stopped, self.open_calls, self.closed = port, np.zeros(2), False, 0, False
        self.lock = threading.Lock()
        self.log: list[str] = []

    def open(self):
        self.open_calls += 1
        self.log.append("open")

    def write(self, q):
        with self.lock:
            if not self.stopped:
                self.q = np.asarray(q, dtype=np.float64).copy()
                self.log.append("write")

    def halt(self):
        self.stopped = True
        self.log.append("halt")

    def release(self):
        self.stopped = False
        self.log.append("release")

    def close(self):
        self.closed = True


class ToyRobot(Variations, Robot):
    embodiment, state_dim, action_dim = "toy", 2, 2

    def __init__(self, config: ToyConfig, task=None, *, bus=None):
        self.config, self.name, self.max_steps, self.bus = config, task or "toy", config.max_steps or 5, bus
        self.safety = JointSafetyLayer(lower=np.full(2, -1.0), upper=np.full(2, 1.0), cap=np.full(2, config.max_delta))
        self.target, self.steps, self._stopped = np.zeros(2), 0, False
        self.current_variation, self.rng = -1, np.random.default_rng()
        self.start()

    def connect(self):
        self.bus = self.bus or FakeToyBus(self.config.port)
        self.bus.open()

    def configure(self):
        self.target = self.bus.q.copy()

    def enable(self):
        self._stopped = False
        self.bus.release()

    def stop(self):
        self._stopped = True
        self.bus.halt()

    def close(self):
        self.bus.close()

    @property
    def latched(self):
        return "the e-stop" if self._stopped else None

    def measure(self):
        return self.bus.q.astype(np.float32)

    def command(self, target):
        self.target, _ = self.safety.apply(np.asarray(target) - self.target, self.target)
        self.bus.write(self.target)
        return self.target.copy()

    def hold(self):
        if self._stopped:
            return False
        self.bus.write(self.target)
        return True

    def reset(self):
        if self.latched:
            raise RuntimeError(f"{self.latched} is latched: call enable() before reset()")
        self.steps = 0
        self.command(np.zeros(2))
        return {"state": self.measure(), "image": {}, "variation": self.current_variation}

    def step(self, action):
        if not self._stopped:
            self.command(self.target + np.asarray(action, dtype=np.float64))
        self.steps += 1
        obs = {"state": self.measure(), "image": {}, "variation": self.current_variation}
        info = {"success": False, "safety_violation": False, "guards": []}
        return obs, 0.0, self._stopped, self.steps >= self.max_steps, info


def make_toy_env(task=None, *, dry_run: bool = False, bus=None, device="cpu", **config):
    from tasks.envs.torchrl_env import TaskEnv

    if not dry_run and bus is None:
        raise RuntimeError("the toy has no hardware here")
    return TaskEnv(ToyRobot(ToyConfig(**config), task, bus=bus), device=device)


@pytest.fixture
def toy():
    spec = register_robot("toy", config=ToyConfig, make=make_toy_env, devices=("keyboard",), fake=__name__)
    yield spec
    unregister_robot("toy")


# ---- the contract ------------------------------------------------------------------------------------------
def test_a_robot_missing_part_of_the_contract_cannot_be_built():
    class NoStop(Robot):  # everything but stop()
        connect = configure = enable = close = measure = command = hold = reset = step = lambda self, *a: None

    with pytest.raises(TypeError, match="abstract method stop"):
        NoStop()
    missing = sorted(Robot.__abstractmethods__)
    assert missing == ["close", "command", "configure", "connect", "enable", "hold", "measure", "reset", "step", "stop"]


def test_the_built_in_robots_implement_it_and_are_registered(xarm_env, allegro_env):
    assert list_robots()[:2] == ["xarm7", "allegro"]
    for env, name in ((xarm_env, "xarm7"), (allegro_env, "allegro")):
        core = robot_core(env)
        assert isinstance(core, Robot) and core.embodiment == name
        assert set(robot_spec(name).options()) >= {"cameras", "image_size", "max_steps"}
        state = core.measure()
        assert state.shape == (core.state_dim,) and state.dtype == np.float32
    assert robot_core(object()) is None


def test_start_closes_what_connect_opened_when_configure_fails():
    class Broken(ToyRobot):
        def configure(self):
            raise ValueError("the controller refused a setting")

    bus = FakeToyBus("p")
    with pytest.raises(ValueError, match="refused"):
        Broken(ToyConfig(), bus=bus)
    assert bus.open_calls == 1 and bus.closed


# ---- a new robot through the registry ------------------------------------------------------------------------
def test_a_new_robot_is_a_config_a_class_and_a_fake(toy):
    env = make_robot_env("toy", "toy", dry_run=True, max_steps=3)
    try:
        check_env_specs(env)
        td = env.rollout(10)
        assert td.shape == (3,) and td["next", "truncated"][-1].item()
        check_device("toy", "keyboard")
        with pytest.raises(UserError, match=r"robot=toy registers no teleop retargeting"):
            make_teleop(env.core, KeyboardTeleop(keys=["w"]))
        with pytest.raises(UserError, match=r"device=vive cannot drive robot=toy; it takes \['keyboard'\]"):
            check_device("toy", "vive")
        # the operator's stop goes to the robot's stop(), latched until an explicit enable()
        stop_robot(env)
        core = env.core
        assert core.bus.log[-1] == "halt" and core.latched == "the e-stop"
        with pytest.raises(RuntimeError, match="the e-stop is latched"):
            env.reset()
        core.enable()
        env.reset()
    finally:
        env.close()
    assert env.core.bus.closed


def test_registry_errors_name_what_exists(toy):
    with pytest.raises(UserError, match=r"robot='tyo' is unknown \(did you mean toy\?\); the robots are \['xarm7', 'allegro', 'toy'\]"):
        robot_spec("tyo")
    with pytest.raises(UserError, match=r"robot=toy has no option 'prot' \(env.prot\); its options: .*'port'"):
        make_robot_env("toy", dry_run=True, prot="/dev/x")
    with pytest.raises(ValueError, match="already registered"):
        register_robot("toy", config=ToyConfig, make=make_toy_env)
    assert robot_spec("toy").resolve("make") is make_toy_env


def test_string_entries_import_nothing_until_used():
    spec = register_robot("lazy_arm", config="tests.tasks.real.test_robot_registry:ToyConfig",
                          make="tests.tasks.real.test_robot_registry:make_toy_env")
    try:
        assert spec.resolve("config") is ToyConfig and "port" in spec.options()
    finally:
        unregister_robot("lazy_arm")


@pytest.fixture
def xarm_env():
    env = make_robot_env("xarm7", "reach_block", dry_run=True, camera_warmup_s=0, image_size=32)
    yield env
    env.close()


@pytest.fixture
def allegro_env():
    pytest.importorskip("can", reason="the Allegro hand's CAN bus is python-can, the [real] extra: "
                                      "pip install -e '.[real]' -c constraints.txt")
    env = make_robot_env("allegro", "allegro_reach", dry_run=True, cameras=())
    yield env
    env.close()
