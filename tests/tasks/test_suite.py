"""The task suite as a whole: every registered task through torchrl and
gymnasium, both cameras, the gallery, the fast render readout, and the Menagerie robot switch.

Tests loop over ``tasks.list_tasks()``, so a new task file is covered without edits here. The
ParallelEnv run of every task is ``@pytest.mark.slow`` (two spawned workers per task); the fast
suite runs it for one task.
"""

from __future__ import annotations

import struct
from pathlib import Path

import gymnasium
import mujoco
import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

import tasks
from mvp_tr.core import keys
from mvp_tr.evaluate import Contender, evaluate_protocol
from tasks.envs.expert_actions import copy_expert_action
from tasks.robots import menagerie

CAMERA_SETS = [("wrist",), ("table",), ("wrist", "table")]
ALL_TASKS = tasks.list_tasks()
ARM_TASKS = [n for n in ALL_TASKS if issubclass(tasks.task_class(n), tasks.ArmTask)]  # the xArm7's (Menagerie xarm7 switch)


# ---- a fake MuJoCo Menagerie ufactory_xarm7 folder --------------------------------------------------
# Written for these tests (not a copy of Menagerie's file): the same body, joint, site, tendon and
# actuator names and the same kinematic chain as Menagerie's xarm7.xml, primitive geometry, the
# gripper's four-bar reduced to joint couplings, and one STL mesh under assets/ (meshdir="assets")
# so the loader's asset paths are exercised.


def _cube_stl(half: float) -> bytes:
    """A binary STL cube of half side ``half`` (12 triangles)."""
    h = half
    v = [(x, y, z) for x in (-h, h) for y in (-h, h) for z in (-h, h)]
    faces = [(0, 1, 3), (0, 3, 2), (4, 6, 7), (4, 7, 5), (0, 4, 5), (0, 5, 1),
             (2, 3, 7), (2, 7, 6), (0, 2, 6), (0, 6, 4), (1, 5, 7), (1, 7, 3)]
    out = bytearray(b"fake cube".ljust(80, b" ")) + struct.pack("<I", len(faces))
    for f in faces:
        out += struct.pack("<3f", 0, 0, 0)
        for i in f:
            out += struct.pack("<3f", *v[i])
        out += b"\0\0"
    return bytes(out)


_FINGER_XML = """\
                      <body name="{side}_outer_knuckle" pos="0 {y:.3f} 0.059">
                        <inertial pos="0 {y_c:.2f} 0.015" mass="0.034" diaginertia="2e-5 2e-5 2e-6"/>
                        <joint name="{side}_driver_joint" axis="{ax} 0 0" class="driver"/>
                        <geom class="visual" type="box" pos="0 {y_g:.3f} 0.02" size="0.01 0.005 0.02"/>
                        <body name="{side}_finger" pos="0 {y:.3f} 0.042">
                          <inertial pos="0 {f_c:.3f} 0.029" mass="0.048" diaginertia="2e-5 2e-5 4e-6"/>
                          <joint name="{side}_finger_joint" axis="{fax} 0 0" class="follower"/>
                          <geom name="{side}_finger_pad_1" type="box" pos="0 {f_p:.3f} 0.04" size="0.015 0.002 0.02"/>
                        </body>
                      </body>
                      <body name="{side}_inner_knuckle" pos="0 {y_c:.2f} 0.074">
                        <inertial pos="0 {y_i:.3f} 0.026" mass="0.023" diaginertia="8e-6 6e-6 3e-6"/>
                        <joint name="{side}_inner_knuckle_joint" axis="{ax} 0 0" range="0 0.85"/>
                      </body>
"""


def _fingers() -> str:
    """Both gripper fingers: the right one is the left one mirrored in y (and its joint axes flipped)."""
    return "".join(_FINGER_XML.format(side=side, y=0.035 * s, y_c=0.02 * s, y_g=0.015 * s, f_c=-0.016 * s,
                                      f_p=-0.024 * s, y_i=0.022 * s, ax=s, fax=-s)
                   for side, s in (("left", 1), ("right", -1)))


FAKE_XML = """<mujoco model="xarm7">
  <compiler angle="radian" autolimits="true" meshdir="assets"/>
  <option integrator="implicitfast"/>
  <asset>
    <material name="white" rgba="1 1 1 1"/>
    <mesh file="link_base.stl"/>
  </asset>
  <default>
    <default class="xarm7">
      <geom type="capsule" size="0.04" material="white"/>
      <joint axis="0 0 1" armature="0.1" range="-6.28319 6.28319" frictionloss="1"/>
      <general biastype="affine" ctrlrange="-6.28319 6.28319"/>
      <default class="size1"><joint damping="10"/><general gainprm="1500" biasprm="0 -1500 -150" forcerange="-50 50"/></default>
      <default class="size2"><joint damping="5"/><general gainprm="1000" biasprm="0 -1000 -100" forcerange="-30 30"/></default>
      <default class="size3"><joint damping="2"/><general gainprm="800" biasprm="0 -800 -80" forcerange="-20 20"/></default>
      <default class="driver"><joint range="0 0.85" armature="0.005" damping="0.1"/></default>
      <default class="follower"><joint range="0 0.85"/></default>
      <default class="visual"><geom contype="0" conaffinity="0" group="2"/></default>
    </default>
  </default>
  <worldbody>
    <body name="link_base" pos="0 0 .12" childclass="xarm7">
      <inertial pos="0 0 0.06" mass="0.886" diaginertia="0.004 0.003 0.002"/>
      <geom type="mesh" mesh="link_base"/>
      <body name="link1" pos="0 0 0.267">
        <inertial pos="0 0.03 -0.01" mass="2.382" diaginertia="0.006 0.005 0.003"/>
        <joint name="joint1" class="size1"/>
        <geom fromto="0 0 -0.1 0 0 0"/>
        <body name="link2" quat="1 -1 0 0">
          <inertial pos="0 -0.13 0.02" mass="1.869" diaginertia="0.0096 0.0094 0.002"/>
          <joint name="joint2" range="-2.059 2.0944" class="size1"/>
          <geom fromto="0 0 0 0 -0.293 0"/>
          <body name="link3" pos="0 -0.293 0" quat="1 1 0 0">
            <inertial pos="0.05 -0.02 -0.01" mass="1.638" diaginertia="0.0035 0.003 0.002"/>
            <joint name="joint3" class="size2"/>
            <geom fromto="0 0 0 0.0525 0 0"/>
            <body name="link4" pos="0.0525 0 0" quat="1 1 0 0">
              <inertial pos="0.07 -0.12 0.01" mass="1.727" diaginertia="0.0066 0.0065 0.0019"/>
              <joint name="joint4" range="-0.19198 3.927" class="size2"/>
              <geom fromto="0 0 0 0.0775 -0.3425 0"/>
              <body name="link5" pos="0.0775 -0.3425 0" quat="1 1 0 0">
                <inertial pos="0 0.016 -0.026" mass="1.32" diaginertia="0.0053 0.005 0.0013"/>
                <joint name="joint5" class="size2"/>
                <geom fromto="0 0 -0.07 0 0 0"/>
                <body name="link6" quat="1 1 0 0">
                  <inertial pos="0.065 0.033 0.021" mass="1.325" diaginertia="0.0025 0.0022 0.0011"/>
                  <joint name="joint6" range="-1.69297 3.14159" class="size3"/>
                  <geom fromto="0 0 0 0.076 0.097 0"/>
                  <body name="link7" pos="0.076 0.097 0" quat="1 -1 0 0">
                    <inertial pos="0 -0.007 -0.011" mass="0.17" diaginertia="0.00013 0.00009 0.00006"/>
                    <joint name="joint7" class="size3"/>
                    <geom type="cylinder" fromto="0 0 -0.02 0 0 0" size="0.04"/>
                    <body name="xarm_gripper_base_link" quat="0 0 0 1">
                      <inertial pos="0 0 0.048" mass="0.542" diaginertia="0.0005 0.0003 0.00025"/>
                      <geom type="box" pos="0 0 0.05" size="0.03 0.05 0.05"/>
{fingers}                      <site name="link_tcp" pos="0 0 .172"/>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <tendon>
    <fixed name="split">
      <joint joint="right_driver_joint" coef="0.5"/>
      <joint joint="left_driver_joint" coef="0.5"/>
    </fixed>
  </tendon>
  <equality>
    <joint joint1="left_driver_joint" joint2="right_driver_joint" polycoef="0 1 0 0 0"/>
    <joint joint1="left_finger_joint" joint2="left_driver_joint" polycoef="0 1 0 0 0"/>
    <joint joint1="right_finger_joint" joint2="right_driver_joint" polycoef="0 1 0 0 0"/>
    <joint joint1="left_inner_knuckle_joint" joint2="left_driver_joint" polycoef="0 1 0 0 0"/>
    <joint joint1="right_inner_knuckle_joint" joint2="right_driver_joint" polycoef="0 1 0 0 0"/>
  </equality>
  <actuator>
    <general name="act1" joint="joint1" class="size1"/>
    <general name="act2" joint="joint2" class="size1" ctrlrange="-2.059 2.0944"/>
    <general name="act3" joint="joint3" class="size2"/>
    <general name="act4" joint="joint4" class="size2" ctrlrange="-0.19198 3.927"/>
    <general name="act5" joint="joint5" class="size2"/>
    <general name="act6" joint="joint6" class="size3" ctrlrange="-1.69297 3.14159"/>
    <general name="act7" joint="joint7" class="size3"/>
    <general name="gripper" tendon="split" forcerange="-50 50" ctrlrange="0 255" biastype="affine" gainprm="0.333" biasprm="0 -100 -10"/>
  </actuator>
  <keyframe>
    <key name="home" qpos="0 -.247 0 .909 0 1.15644 0 0 0 0 0 0 0" ctrl="0 -.247 0 .909 0 1.15644 0 0"/>
  </keyframe>
</mujoco>
""".format(fingers=_fingers())

def make_fake_menagerie(root: Path) -> Path:
    """Write ``root/ufactory_xarm7/{xarm7.xml, assets/link_base.stl}`` and return the folder."""
    folder = root / "ufactory_xarm7"
    (folder / "assets").mkdir(parents=True)
    (folder / "assets" / "link_base.stl").write_bytes(_cube_stl(0.05))
    (folder / "xarm7.xml").write_text(FAKE_XML)
    return folder


# ---- torchrl and gymnasium, every task ---------------------------------------------------------------
@pytest.mark.parametrize("name", ALL_TASKS)
def test_check_env_specs_every_camera_set(name):
    frames = {}
    for cameras in CAMERA_SETS:
        env = tasks.make_env(name, cameras=cameras, image_size=24, seed=0)
        check_env_specs(env, seed=0)
        env.set_variation(2)
        td = env.reset()
        assert set(td["observation", "image"].keys()) == set(cameras)
        for cam in cameras:
            img = td[keys.image_key(cam)]
            assert img.dtype == torch.uint8 and img.shape == (24, 24, 3) and img.float().std() > 5
            frames.setdefault(cam, []).append(img)
        env.close()
    for cam, imgs in frames.items():  # a camera renders the same frame whatever else is rendered
        assert all(torch.equal(imgs[0], other) for other in imgs[1:]), cam
    assert (frames["wrist"][0].float() - frames["table"][0].float()).abs().mean() > 10  # two real viewpoints


@pytest.mark.parametrize("name", ALL_TASKS)
def test_gymnasium_id_every_task(name):
    env = gymnasium.make(tasks.gym_id(name), cameras=("wrist", "table"), image_size=24)
    obs, info = env.reset(seed=0, options={"variation": 1})
    assert env.observation_space.contains(obs) and obs["variation"].tolist() == [1]
    obs, reward, terminated, truncated, info = env.step(np.zeros(env.action_space.shape, dtype=np.float32))
    assert env.observation_space.contains(obs) and reward == 0.0 and not info["safety_violation"]
    assert set(obs["image"]) == {"wrist", "table"}
    env.close()


def _check_parallel(env):
    check_env_specs(env, seed=0)
    td = env.rollout(4)
    assert td.shape == (2, 4)
    imgs = td["next", keys.image_key("wrist")]
    assert imgs.dtype == torch.uint8 and imgs.float().std() > 5
    assert not torch.equal(td["observation", "state"][0], td["observation", "state"][1])  # two workers, two seeds


def _parallel_run(name, **kwargs):
    env = tasks.make_env(name, num_envs=2, image_size=24, seed=0, **kwargs)
    try:
        _check_parallel(env)
    finally:
        env.close()


class _CopyExpert(torch.nn.Module):
    def forward(self, td):
        return copy_expert_action(td)


def test_make_env_num_envs_two_workers_and_batched_evaluation():  # ~20 s: two spawned workers
    """make_env(num_envs=2) (both cameras, the expert in each worker) passes check_env_specs; evaluate_protocol on it runs blocks of 2 variations per
    model (reset(variation=k) per worker) with the same successes and episode lengths as one env, on both
    splits; the workers' variations persist until evaluation restores random resets."""
    single = tasks.make_env("reach_block", image_size=24, seed=0, expert_actions=True)
    batched = tasks.make_env("reach_block", num_envs=2, cameras=("wrist", "table"), image_size=24, seed=0,
                             expert_actions=True)
    try:
        _check_parallel(batched)
        models = {"expert": Contender(_CopyExpert()), "again": Contender(_CopyExpert())}
        for split, n in (("test", 5), ("val", 3)):
            ref = evaluate_protocol(single, models, variations=n, split=split, progress=False)
            got = evaluate_protocol(batched, models, variations=n, split=split, progress=False)
            for alias in models:
                assert [(t.variation, t.success, t.steps) for t in got[alias]] == \
                    [(t.variation, t.success, t.steps) for t in ref[alias]]
                assert all(t.success for t in got[alias]) and {t.split for t in got[alias]} == {split}
        td = batched.reset(list_of_kwargs=[{"variation": 3}, {"variation": 1, "split": "val"}])
        assert td["variation"].flatten().tolist() == [3, keys.variation_id(1, "val")]
        assert batched.reset()["variation"].flatten().tolist() == [3, keys.variation_id(1, "val")]  # it persists
        evaluate_protocol(batched, models, variations=1, progress=False)
        assert batched.reset()["variation"].flatten().tolist() == [keys.RANDOM_VARIATION] * 2
        with pytest.raises(TypeError, match="unexpected keyword arguments \\['colour'\\]"):
            single.reset(colour="red")
    finally:
        single.close()
        batched.close()


def test_make_env_num_envs_rejects_bad_counts_and_options_before_spawning():
    with pytest.raises(ValueError, match="num_envs"):
        tasks.make_env("reach_block", num_envs=0)
    with pytest.raises(ValueError, match="unknown option"):
        tasks.make_env("reach_block", num_envs=2, no_such_option=1)


@pytest.mark.slow
@pytest.mark.parametrize("name", ALL_TASKS)
def test_make_env_num_envs_two_workers_every_task(name):  # ~10 s per task
    _parallel_run(name)


# ---- rendering ------------------------------------------------------------------------------------------
def test_rendered_frames_are_mujoco_renderer_frames_in_chw():
    """High quality keeps MuJoCo's own render settings: core.render() is a stock Renderer's frame, HWC."""
    core = tasks.make_sim("close_fridge", cameras=("table", "wrist"), image_size=40, seed=0, render_quality="high")
    core.set_variation(1)
    frames = core.reset()["image"]
    reference = mujoco.Renderer(core.model, 40, 40)
    try:
        for cam in ("table", "wrist"):
            reference.update_scene(core.data, camera=cam)
            assert frames[cam].shape == (40, 40, 3)
            assert np.array_equal(frames[cam], reference.render())
    finally:
        reference.close()
        core.close()


def test_gallery_writes_one_labelled_grid_per_task(tmp_path):
    from PIL import Image

    from tasks import gallery

    paths = gallery.main(["--out", str(tmp_path), "--variations", "0", "7", "--resets", "1", "--size", "32"])
    assert sorted(p.name for p in paths) == sorted(f"{n}.png" for n in ALL_TASKS)
    img = np.asarray(Image.open(tmp_path / "close_fridge.png"))
    assert img.shape == (gallery.TITLE_H + 2 * (gallery.LABEL_H + 32), 3 * 32, 3)
    tiles = img[gallery.TITLE_H + gallery.LABEL_H:gallery.TITLE_H + gallery.LABEL_H + 32]  # the wrist row
    assert np.abs(tiles[:, :32].astype(int) - tiles[:, 32:64]).mean() > 1  # variations 0 and 7 differ
    with pytest.raises(ValueError, match="unknown task"):
        gallery.write_gallery(tmp_path, ["no_such_task"])


# ---- the Menagerie switch -------------------------------------------------------------------------------
def test_menagerie_missing_copy_is_one_clear_error(monkeypatch, tmp_path):
    monkeypatch.delenv(menagerie.ENV_VAR, raising=False)
    with pytest.raises(ValueError, match=r"menagerie_path.*MVP_TR_MENAGERIE.*git clone .*mujoco_menagerie") as err:
        tasks.make_env("reach_block", robot="menagerie")
    assert "\n" not in str(err.value)
    with pytest.raises(ValueError, match=r"no ufactory_xarm7/xarm7.xml under .*MVP_TR_MENAGERIE"):
        tasks.make_env("reach_block", robot="menagerie", menagerie_path=str(tmp_path))
    monkeypatch.setenv(menagerie.ENV_VAR, str(tmp_path / "missing"))
    with pytest.raises(ValueError, match="no ufactory_xarm7/xarm7.xml under"):
        tasks.make_sim("close_fridge", robot="menagerie")
    with pytest.raises(ValueError, match="robot='kuka'"):
        tasks.make_env("reach_block", robot="kuka")


def test_menagerie_fake_copy_loads_through_the_switch(monkeypatch, tmp_path):
    folder = make_fake_menagerie(tmp_path / "mujoco_menagerie")
    builtin = tasks.make_sim("reach_block", image_size=24)
    core = tasks.make_sim("reach_block", image_size=24, robot="menagerie", menagerie_path=str(folder.parent))
    m = core.model
    assert core.robot is menagerie.MENAGERIE and m.nmesh == 1 and m.nu == 8
    assert [m.actuator(i).name for i in range(m.nu)] == [f"act{i}" for i in range(1, 8)] + ["gripper"]
    core.set_variation(0)
    core.reset()
    builtin.set_variation(0)
    builtin.reset()
    # same kinematic chain: the TCP at home is where the built-in robot's is; tcp == Menagerie's link_tcp
    assert np.allclose(core.tcp_pos(), builtin.tcp_pos(), atol=1e-6)
    assert np.allclose(core.data.site("tcp").xpos, core.data.site("link_tcp").xpos)
    for _ in range(4):  # close the gripper: the normalised command maps to Menagerie's 0..255 tendon actuator
        obs, *_ = core.step(np.array([0.0] * 7 + [0.25], dtype=np.float32))
    assert core.data.ctrl[7] == pytest.approx(255.0) and 0.3 < obs["state"][7] <= 1.0
    # the environment variable works too, through make_env and a registered expert
    monkeypatch.setenv(menagerie.ENV_VAR, str(folder))
    env = tasks.make_env("reach_block", cameras=("wrist", "table"), image_size=24, robot="menagerie", seed=0)
    check_env_specs(env, seed=0)
    env.set_variation(5)
    td = env.rollout(env.max_steps, policy=tasks.expert("reach_block")(env))
    assert td["next", keys.SUCCESS].any()
    env.close()


@pytest.mark.parametrize("name", ARM_TASKS)
def test_menagerie_switch_builds_every_task(name, tmp_path):
    folder = make_fake_menagerie(tmp_path)
    core = tasks.make_sim(name, cameras=("wrist",), image_size=24, robot="menagerie", menagerie_path=str(folder))
    core.set_variation(0)
    obs = core.reset()
    obs, *_ = core.step(np.zeros(8, dtype=np.float32))
    assert obs["image"]["wrist"].std() > 5 and np.isfinite(core.data.qpos).all()
    assert np.abs(obs["state"][:7] - tasks.robots.HOME).max() < 0.05  # the servos hold the home pose
    core.close()


# ---- the random scenes of the sim MAE's pre-training frames ---------------------------------------
def test_random_scenes_draw_the_projects_xarm7_and_are_deterministic():
    """Segmentation of random-scene frames: the built-in xArm7 (its link geoms) is drawn in most frames."""
    from tasks.sim.random_scene import RandomSceneRenderer, _in_subtree

    r = RandomSceneRenderer(size=48, seed=3)
    seg = mujoco.Renderer(r.model, 48, 48)
    seg.enable_segmentation_rendering()
    try:
        m = r.model
        assert m.nu == 8 and m.body("link7") is not None  # the project's own arm, actuators and all
        arm = m.body("link_base").id
        arm_geoms = {g for g in range(m.ngeom) if _in_subtree(m, int(m.geom_bodyid[g]), arm)}
        shown = 0
        for i in range(12):
            frame = r.frame(i)
            seg.update_scene(r.data, r.cam)
            ids = seg.render()[..., 0]
            shown += bool(set(np.unique(ids)) & arm_geoms)
        assert shown >= 6, f"the arm is drawn in only {shown}/12 frames"
        assert np.array_equal(r.frame(5), r.frame(5)) and not np.array_equal(r.frame(5), r.frame(6))
        assert frame.shape == (48, 48, 3) and frame.dtype == np.uint8
    finally:
        seg.close()
        r.close()


def test_renderer_called_from_another_thread_renders_the_same_frame():
    """MuJoCo's EGL context belongs to the thread that made it (a Ray actor may step the env from
    another): the renderer rebuilds itself in the calling thread instead of failing."""
    import threading

    import mujoco

    from tasks.sim.render import CameraRenderer

    xml = ('<mujoco><worldbody><light pos="0 0 2"/><camera name="c" pos="0 0 1"/>'
           '<geom size=".1" rgba="1 0 0 1"/></worldbody></mujoco>')
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    r = CameraRenderer(model, ("c",), 32)
    here = r.render(data)["c"]
    there = {}
    t = threading.Thread(target=lambda: there.update(frame=r.render(data)["c"]))
    t.start()
    t.join()
    assert "frame" in there and (there["frame"] == here).all() and here.any()
    r.close()
