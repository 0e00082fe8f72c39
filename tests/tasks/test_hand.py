"""The Allegro hand tasks: the MJCF against the reference figures, the shared safety layer on 16
joints, the object split, success criteria, the Menagerie switch, and the tasks through compare.

The registry-wide checks (check_env_specs on every camera set, the gymnasium ids and
``check_env``, expert success on the fixed variations and random resets, the gallery) cover the
hand tasks through ``tasks.list_tasks()`` in test_suite.py and test_registry_and_adapters.py.
"""

from __future__ import annotations

import re
from pathlib import Path

import gymnasium
import mujoco
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import tasks
from mvp_tr.core import keys
from tasks.allegro_reach import CATALOGUE, SEEN, UNSEEN, object_info
from tasks.sim.hand import HAND_HOME, HAND_JOINTS, HAND_XML, PALM_TOP, hand_joint_limits

HAND_TASKS = ("allegro_reach", "allegro_flip")

# joint ranges (rad), the figures of Menagerie's wonik_allegro that tasks/robots/allegro.xml follows
FINGER_RANGES = [(-0.47, 0.47), (-0.196, 1.61), (-0.174, 1.709), (-0.227, 1.618)]
THUMB_RANGES = [(0.263, 1.396), (-0.105, 1.163), (-0.189, 1.644), (-0.162, 1.719)]


def _rollout(core, policy, steps=None):
    info = {}
    for _ in range(steps or core.max_steps):
        _, _, terminated, truncated, info = core.step(policy.act())
        if terminated or truncated:
            break
    return info


# ---- the MJCF --------------------------------------------------------------------------------------
def test_mjcf_matches_the_reference_kinematics():
    m = mujoco.MjModel.from_xml_path(str(HAND_XML))
    assert m.nu == 16 and [m.joint(j).name for j in HAND_JOINTS] == list(HAND_JOINTS)
    assert np.allclose(hand_joint_limits(m), FINGER_RANGES * 3 + THUMB_RANGES)
    for j in HAND_JOINTS:
        assert m.dof_damping[m.joint(j).dofadr[0]] == pytest.approx(1.0)
    for a in range(m.nu):  # position servos, kp 10, ranges inherited from their joints
        assert m.actuator_gainprm[a, 0] == pytest.approx(10.0) and m.actuator_biasprm[a, 1] == pytest.approx(-10.0)
        assert np.allclose(m.actuator_ctrlrange[a], m.jnt_range[m.actuator_trnid[a, 0]])
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    # palm up, fingers along +x: straight fingers lie in the palm plane, ring..index spaced 4.35 cm in y
    tips = np.array([d.site(f"{f}_tip").xpos for f in ("ff", "mf", "rf")])
    assert np.allclose(tips[:, 0], 0.136, atol=3e-3) and np.allclose(tips[:, 2], 0.25, atol=2e-3)
    assert tips[0, 1] < tips[1, 1] < tips[2, 1]
    d.qpos[1:4] = 1.2  # flexing the index curls it up and back over the palm (the palm normal is world +z)
    mujoco.mj_kinematics(m, d)
    tip = d.site("ff_tip").xpos
    assert tip[2] > PALM_TOP + 0.02 and tip[0] < 0.05
    assert PALM_TOP == pytest.approx(d.geom("palm").xpos[2] + 0.0204)


def test_proprio_is_the_sixteen_joint_angles_and_actions_are_capped_deltas():
    env = tasks.make_env("allegro_reach", image_size=32, seed=0)
    env.set_variation(0)
    td = env.reset()
    assert td[keys.STATE].shape == (16,)
    assert torch.allclose(td[keys.STATE], torch.as_tensor(HAND_HOME, dtype=torch.float32), atol=1e-6)
    assert torch.allclose(env.action_spec.space.high, torch.full((16,), 0.1))
    assert env.core.config.control_dt == pytest.approx(0.2)  # 5 Hz, as the arm
    td["action"] = torch.zeros(16).index_fill_(0, torch.tensor([1]), 1.0)  # +1 rad on ffj1: capped at 0.1
    td = env.step(td)["next"]
    assert env.core.target[1] == pytest.approx(HAND_HOME[1] + 0.1)
    assert env.safety.counts["delta_clipped"] == 1 and not td[keys.SAFETY_VIOLATION].item()
    env.close()


def test_safety_layer_holds_nan_and_clips_at_the_joint_limits():
    core = tasks.make_sim("allegro_flip", image_size=24, seed=0)
    core.set_variation(0)
    core.reset()
    before = core.target.copy()
    action = np.zeros(16, dtype=np.float32)
    action[5] = np.nan
    _, _, _, _, info = core.step(action)
    assert np.array_equal(core.target, before) and info["safety_violation"] and core.safety.counts["nonfinite"] == 1
    core.step(np.zeros(8, dtype=np.float32))  # the arm's action size: rejected, held
    assert core.safety.counts["bad_shape"] == 1 and np.array_equal(core.target, before)
    for _ in range(30):  # push thj0 down: it stops at its lower limit plus the margin
        core.step(np.full(16, -0.1, dtype=np.float32))
    lower = np.array(FINGER_RANGES * 3 + THUMB_RANGES)[:, 0] + core.config.joint_margin
    assert np.allclose(core.target, lower) and core.safety.counts["limit_clipped"] > 0
    assert np.all(core.joint_state() >= lower - 0.03)  # the servos follow the clipped targets
    core.reset()
    assert not core.safety.episode_flagged


# ---- allegro_reach: objects, success ------------------------------------------------------------------
def test_object_split_is_fixed_and_disjoint():
    assert len(SEEN) == 8 and len(UNSEEN) == 45 and not set(SEEN) & set(UNSEEN)
    assert set(SEEN) | set(UNSEEN) <= set(CATALOGUE)
    assert object_info("small_blue_ball") == ("blue", "ball", "small") and object_info("yellow_cube")[2] == "medium"
    core = tasks.make_sim("allegro_reach", image_size=24, seed=0)
    core.set_variation(3)
    core.reset()
    assert core.object_name == SEEN[3]
    names = set()
    for block in range(3):  # the three unseen blocks of 16 variations cover all 45 unseen objects
        core = tasks.make_sim("allegro_reach", image_size=24, objects="unseen", unseen_block=block)
        for k in range(16):
            core.set_variation(k)
            core.reset()
            names.add(core.object_name)
    assert names == set(UNSEEN)


@pytest.mark.parametrize("bad, message", [
    ({"objects": "golden_cube"}, "unknown object 'golden_cube'"),
    ({"objects": "yellow_pyramid"}, "shape in"),
    ({"distractor": "red"}, "unknown object 'red'"),
    ({"unseen_block": 3}, "unseen_block=3 must be 0, 1 or 2"),
])
def test_bad_object_options_are_one_clear_error(bad, message):
    with pytest.raises(ValueError, match=message) as err:
        tasks.make_sim("allegro_reach", image_size=24, **bad)
    assert "\n" not in str(err.value)
    with pytest.raises(ValueError, match=r"unknown option\(s\) \['objects'\] for task 'allegro_flip'"):
        tasks.make_sim("allegro_flip", image_size=24, objects="yellow_cube")  # one object, its cube


def test_the_object_drawn_is_the_one_named_and_rendered_in_its_colour():
    core = tasks.make_sim("allegro_reach", cameras=("wrist",), image_size=64, objects="blue_cube", seed=0)
    core.set_variation(5)
    blue = core.reset()["image"]["wrist"].transpose(2, 0, 1).astype(np.float32)  # [3, H, W]
    core = tasks.make_sim("allegro_reach", cameras=("wrist",), image_size=64, objects="yellow_cube", seed=0)
    core.set_variation(5)
    yellow = core.reset()["image"]["wrist"].transpose(2, 0, 1).astype(np.float32)
    diff = np.abs(blue - yellow).sum(0) > 60  # only the object's pixels change
    assert 10 < diff.sum() < 0.2 * diff.size
    assert blue[2][diff].mean() > blue[0][diff].mean() and yellow[0][diff].mean() > yellow[2][diff].mean()
    assert core.object_name == "yellow_cube" and core.object_for(None) == "yellow_cube"


def test_reach_success_needs_the_index_tip_on_the_object_top():
    core = tasks.make_sim("allegro_reach", image_size=24)
    core.set_variation(0)
    core.reset()
    assert not core.is_success()  # the straight hand at reset
    policy = tasks.expert("allegro_reach")(core)
    info = _rollout(core, policy)
    assert info["success"] and np.linalg.norm(core.tip_pos("ff") - core.object_top()) <= 0.022
    core.data.site_xpos[core.tip_sites["ff"]] = core.object_top() + np.array([0.0, 0.0, 0.03])  # 3 cm above
    assert not core.is_success()


def test_distractor_sits_beside_the_object_and_is_counted_apart():
    core = tasks.make_sim("allegro_reach", image_size=24, objects="yellow_cube", distractor="red_ball")
    core.set_variation(0)
    core.reset()
    gap = np.linalg.norm(core.object_top("distractor")[:2] - core.object_top()[:2])
    assert gap > 0.03 and abs(core.data.body("distractor").xpos[2] - core.data.body("object").xpos[2]) < 0.01
    policy = tasks.expert("allegro_reach")(core)
    assert _rollout(core, policy)["success"] and not core.reached_distractor()
    plain = tasks.make_sim("allegro_reach", image_size=24)
    plain.set_variation(0)
    plain.reset()
    assert plain.data.body("distractor").xpos[2] < 0 and not plain.reached_distractor()  # parked under the table


# ---- allegro_flip ---------------------------------------------------------------------------------------
def test_flip_success_needs_another_face_up_and_settled():
    core = tasks.make_sim("allegro_flip", image_size=24)
    core.set_variation(0)
    core.reset()
    assert core.up_face()[:2] == (2, 1.0) and not core.is_success()
    jnt = core.model.body("cube").jntadr[0]
    adr = core.model.jnt_qposadr[jnt]
    for angle, success in ((np.pi / 4, False), (np.pi / 2, True), (np.pi, True)):
        core.data.qpos[adr + 3:adr + 7] = (np.cos(angle / 2), 0.0, np.sin(angle / 2), 0.0)  # about the cube's y
        mujoco.mj_kinematics(core.model, core.data)
        assert core.is_success() == success, angle
    core.reset()
    info = _rollout(core, tasks.expert("allegro_flip")(core))
    assert info["success"] and core.up_face()[:2] != (2, 1.0)


def test_flip_random_resets_move_and_turn_the_cube():
    core = tasks.make_sim("allegro_flip", image_size=24, seed=5)
    poses = []
    for _ in range(3):
        core.reset()
        poses.append(core.data.body("cube").xquat.copy())
    assert not np.allclose(poses[0], poses[1]) and core.cube_pos()[2] == pytest.approx(PALM_TOP + 0.015, abs=2e-3)


# ---- the wide variants ----------------------------------------------------------------------------------
def _box_centre_reaches(name: str) -> list[bool]:
    """For each test variation: does a fingertip parked at the placement box's centre, at the object
    top's height, already count as reached? (what a policy that never looks gets)"""
    core = tasks.make_sim(name, image_size=16)
    centre = np.mean(core.area, axis=0)
    out = []
    for k in range(16):
        core.set_variation(k)
        core.reset()
        top = core.object_top()
        out.append(bool(np.linalg.norm(top - np.array([*centre, top[2]])) <= core.success_radius))
    return out


def test_reach_wide_needs_the_object_where_allegro_reach_does_not():
    assert all(_box_centre_reaches("allegro_reach"))  # why every encoder scores 100 % there
    assert sum(_box_centre_reaches("allegro_reach_wide")) <= 4  # only the central cells
    wide = tasks.make_sim("allegro_reach_wide", image_size=16)
    (lo, hi), (old_lo, old_hi) = wide.area, tasks.task_class("allegro_reach").area
    assert np.all(lo <= old_lo) and np.all(hi >= old_hi) and np.prod(hi - lo) > 3 * np.prod(old_hi - old_lo)
    wide.set_variation(5)
    wide.reset()
    assert _rollout(wide, tasks.expert("allegro_reach_wide")(wide))["success"]


def _turn(core, body, angle):
    """Turn ``body`` about its own y axis by ``angle`` (rad); -pi/2 brings its +x face up."""
    adr = core.model.jnt_qposadr[core.model.body(body).jntadr[0]]
    core.data.qpos[adr + 3:adr + 7] = (np.cos(angle / 2), 0.0, np.sin(angle / 2), 0.0)
    mujoco.mj_kinematics(core.model, core.data)


def test_flip_wide_counts_only_the_far_face_up_with_the_cube_on_the_palm():
    core = tasks.make_sim("allegro_flip_wide", image_size=24)
    old = tasks.make_sim("allegro_flip", image_size=24)
    for c in (core, old):
        c.set_variation(0)
        c.reset()
    adr = core.model.jnt_qposadr[core.model.body("cube").jntadr[0]]
    # about the cube's y axis: -90 deg brings its +x face up (tipped toward the wrist), +90 its -x face
    for angle, wide_ok, old_ok in ((-np.pi / 2, True, True), (np.pi / 2, False, True), (np.pi, False, True),
                                   (np.pi / 4, False, False)):
        for c in (core, old):
            _turn(c, "cube", angle)
        assert (core.is_success(), old.is_success()) == (wide_ok, old_ok), angle
    core.data.qpos[adr + 2] -= 0.05  # the far face up, but the cube fell off the palm
    mujoco.mj_kinematics(core.model, core.data)
    assert not core.is_success()
    core.set_variation(9)
    core.reset()
    info = _rollout(core, tasks.expert("allegro_flip_wide")(core))
    assert info["success"] and core.up_face()[:2] == (0, 1.0)


def test_flip_target_puts_the_marked_cube_in_either_lane_and_needs_the_other_one_standing():
    core = tasks.make_sim("allegro_flip_target", image_size=24)
    sides = []
    for k in range(16):
        core.set_variation(k)
        core.reset()
        sides.append(core.side)
        target, other = core.cube_pos(), core.data.body("other").xpos
        assert np.sign(target[1]) == (1 if core.side else -1) and np.sign(other[1]) == -np.sign(target[1])
        assert abs(target[0] - other[0]) < 1e-6 and not core.is_success()
    grid = np.array(sides).reshape(4, 4)
    assert (grid.sum(0) == 2).all() and (grid.sum(1) == 2).all()  # a chessboard: each side on every row and column
    _turn(core, "cube", -np.pi / 2)
    assert core.is_success()
    _turn(core, "other", -np.pi / 2)  # the other cube tipped as well: no success
    assert not core.is_success()
    _turn(core, "other", 0.0)
    _turn(core, "cube", np.pi / 2)  # the target's near face up: the wrong way
    assert not core.is_success()
    names = tasks.task_class("allegro_flip_target").privileged_names
    assert len(names) == core.privileged_state().shape[0] == 21


def test_flip_target_cue_is_a_marker_on_the_target_or_the_colour_and_is_checked():
    def blue_vs_orange(core, k):
        """(bluish pixels, mean column of the bluish ones - mean column of the orange ones) at variation k."""
        core.set_variation(k)
        img = core.reset()["image"]["wrist"].astype(int)  # [H, W, 3] uint8
        blue = np.argwhere(img[..., 2] - img[..., 0] > 80)[:, 1]
        orange = np.argwhere((img[..., 0] > 150) & (img[..., 2] < 60))[:, 1]
        return len(blue), blue.mean() - orange.mean()

    marker = tasks.make_sim("allegro_flip_target", image_size=96)
    colour = tasks.make_sim("allegro_flip_target", image_size=96, cue="colour")
    for k in (0, 1):  # side 0 (the target left in the image), then side 1
        (m_n, m_dx), (c_n, c_dx) = blue_vs_orange(marker, k), blue_vs_orange(colour, k)
        # the marker is blue on the target's side; with cue=colour the other cube is the blue one
        assert (m_dx < 0) == (marker.side == 0) and (c_dx > 0) == (colour.side == 0)
        assert 0 < m_n < c_n / 2  # the marker is a small square, the blue cube a whole cube
    assert marker.model.geom("marker").contype == 0 and "marker" not in [colour.model.geom(i).name
                                                                            for i in range(colour.model.ngeom)]
    for bad, message in (({"cue": "size"}, "cue='size'; choose one of"), ({"marker": 0.05}, "marker=0.05 m is outside")):
        with pytest.raises(ValueError, match=message):
            tasks.make_sim("allegro_flip_target", **bad)


@pytest.mark.parametrize("variation", [0, 1])  # one of each side
def test_flip_target_needs_the_lane_the_camera_shows(variation):
    """The expert flips the marked cube; the same motion on the other lane (what a controller that
    cannot see the marker does half the time) tips the other one and fails."""
    from tasks.allegro_flip_target import AllegroFlipTargetExpert

    class OtherLane(AllegroFlipTargetExpert):
        def _goals(self, core):
            real, core.side = core.side, 1 - core.side
            pos = core.cube_pos
            core.cube_pos = lambda: pos() * np.array([1.0, -1.0, 1.0])  # the mirrored cube: the other one's place
            try:
                return super()._goals(core)
            finally:
                core.side = real
                del core.cube_pos

    for policy, ok in ((AllegroFlipTargetExpert, True), (OtherLane, False)):
        core = tasks.make_sim("allegro_flip_target", image_size=24, seed=0)
        core.set_variation(variation)
        core.reset()
        info = _rollout(core, policy(core))
        assert bool(info["success"]) is ok, policy.__name__


# ---- gymnasium ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", HAND_TASKS)
def test_gymnasium_check_env(name):
    env = gymnasium.make(tasks.gym_id(name), image_size=32).unwrapped
    check_env(env, skip_render_check=True)
    env.close()


# ---- the Menagerie switch -------------------------------------------------------------------------------
def make_fake_menagerie_hand(root: Path) -> Path:
    """``root/wonik_allegro/right_hand.xml``: written for these tests from the project's own MJCF
    with Menagerie's layout (the ``palm`` body at the top of the worldbody with its own palm pose,
    the same joint and actuator names, fingertip *bodies* ``ff_tip`` ... instead of sites, no scene)."""
    xml = HAND_XML.read_text()
    xml = re.sub(r'<site name="(\w\w)_tip" pos="([^"]+)" size="[^"]+"/>', r'<body name="\1_tip" pos="\2"/>', xml)
    start, end = xml.index("<worldbody>"), xml.index("</worldbody>")
    palm = xml[xml.index('<body name="palm"'):xml.rindex("</body>", start, xml.rindex("</body>", start, end))]
    xml = xml[:start] + "<worldbody>\n" + palm + "</body>\n" + xml[end:]
    xml = re.sub(r"<visual>.*?</visual>|<asset>.*?</asset>", "", xml, flags=re.S)
    folder = root / "wonik_allegro"
    folder.mkdir(parents=True)
    (folder / "right_hand.xml").write_text(xml.replace('<mujoco model="mvp_tr_allegro">', '<mujoco model="allegro_right">'))
    return folder


def test_menagerie_hand_loads_through_the_switch(tmp_path):
    folder = make_fake_menagerie_hand(tmp_path / "mujoco_menagerie")
    core = tasks.make_sim("allegro_reach", cameras=("wrist",), image_size=32, robot="menagerie",
                          menagerie_path=str(folder.parent))
    builtin = tasks.make_sim("allegro_reach", cameras=("wrist",), image_size=32)
    for c in (core, builtin):
        c.set_variation(4)
        c.reset()
    assert core.model.nu == 16 and core.model.site("ff_tip").id >= 0
    assert np.allclose(core.tip_pos("ff"), builtin.tip_pos("ff"), atol=1e-6)  # the same palm pose
    assert _rollout(core, tasks.expert("allegro_reach")(core))["success"]


def test_menagerie_hand_missing_copy_is_one_clear_error(tmp_path, monkeypatch):
    monkeypatch.delenv("MVP_TR_MENAGERIE", raising=False)
    with pytest.raises(ValueError, match=r"menagerie_path.*MVP_TR_MENAGERIE.*mujoco_menagerie"):
        tasks.make_sim("allegro_flip", robot="menagerie")
    with pytest.raises(ValueError, match="no wonik_allegro/right_hand.xml under"):
        tasks.make_sim("allegro_flip", robot="menagerie", menagerie_path=str(tmp_path))


# ---- through the pipeline -------------------------------------------------------------------------------
def test_eval_sets_are_the_tasks_own_and_checked():
    from mvp_tr.core.errors import UserError
    from mvp_tr.study.inputs import resolve_eval_sets

    kw = dict(env_cfg={}, camera="wrist", image_size=32, seed=0)
    sets = resolve_eval_sets("allegro_reach", None, **kw)
    assert sets == {"unseen": [{"objects": "unseen", "unseen_block": b} for b in range(3)]}
    assert resolve_eval_sets("allegro_reach", {}, **kw) == {}
    assert resolve_eval_sets("allegro_reach", {"wood": {"objects": "wood_cube"}}, **kw) == {"wood": [{"objects": "wood_cube"}]}
    with pytest.raises(UserError, match="unknown option"):
        resolve_eval_sets("allegro_reach", {"bad": {"colour": "red"}}, **kw)
    with pytest.raises(UserError, match="non-empty list"):
        resolve_eval_sets("allegro_reach", {"bad": []}, **kw)
    with pytest.raises(UserError, match="unknown object"):
        resolve_eval_sets("allegro_reach", {"bad": {"objects": "golden_cube"}}, **kw)
