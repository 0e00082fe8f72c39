"""Manipulation tasks: push_cube, pick_cube, pick_fruit, pick_sink.

Experts (16 variations + 10 random resets here; 100 resets behind ``-m slow``), success criteria
that can fail, wrist-camera visibility, pick_fruit's balance and pick_sink's clutter.
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
import torch

import tasks
from mvp_tr.core import keys
from tasks.pick_fruit import FRUITS
from tasks.pick_sink import FOOTPRINT, INNER, RIM, SINK_CENTRE, _kind, clutter_layout

MANIP = ("push_cube", "pick_cube", "pick_fruit", "pick_sink")


def zero_policy(tensordict):  # torchrl reads a policy's argument names: keep "tensordict"
    return tensordict.set("action", torch.zeros(8))


def _object(core) -> str:
    """The body the task is about."""
    return {"push_cube": "cube", "pick_cube": "cube", "pick_sink": "bottle"}.get(core.name, getattr(core, "fruit", ""))


def _wins(env, policy, n: int) -> tuple[int, list[int]]:
    wins, lengths = 0, []
    for _ in range(n):
        td = env.rollout(env.max_steps, policy=policy)
        ok = bool(td["next", keys.SUCCESS].any())
        wins += ok
        lengths.append(td.shape[0])
        if ok:  # success terminates the episode with reward 1
            assert td["next", "terminated"][-1].item() and td["next", "reward"][-1].item() == 1.0
    return wins, lengths


def test_all_manip_tasks_registered():
    assert set(MANIP) <= set(tasks.list_tasks())
    assert tasks.gym_id("pick_sink") == "mvp_tr/PickSink-v0"
    assert tasks.make_sim("pick_sink", image_size=16).controller_hidden == (512, 256, 128)
    for name in ("push_cube", "pick_cube", "pick_fruit"):
        assert tasks.make_sim(name, image_size=16).controller_hidden == (256, 128, 64)


@pytest.mark.parametrize("name", MANIP)
def test_expert_variations_and_ten_resets(name):  # 16 variations + 10 random resets: 3-12 s per task
    env = tasks.make_env(name, image_size=16, seed=0)
    policy = tasks.expert(name)(env)
    per_variation = []
    for k in range(16):
        env.set_variation(k)
        per_variation.append(_wins(env, policy, 1)[0])
    assert sum(per_variation) >= 15, f"{name} expert: {per_variation}"
    env.set_variation(None)
    wins, _ = _wins(env, policy, 10)
    assert wins >= 9, f"{name} expert: {wins}/10 random resets"
    assert env.safety.counts["delta_clipped"] == 0 and env.safety.counts["bad_shape"] == 0


@pytest.mark.slow
@pytest.mark.parametrize("name", MANIP)
def test_expert_hundred_random_resets(name):  # 10-45 s per task
    env = tasks.make_env(name, image_size=16, seed=1)
    wins, _ = _wins(env, tasks.expert(name)(env), 100)
    assert wins >= 90, f"{name} expert: {wins}/100 random resets"


@pytest.mark.parametrize("name", MANIP)
def test_zero_policy_never_succeeds(name):
    env = tasks.make_env(name, image_size=16, max_steps=15, seed=0)
    assert _wins(env, zero_policy, 3)[0] == 0


@pytest.mark.parametrize("name", MANIP)
def test_wrist_camera_sees_the_object(name):
    """Segmentation render of the wrist camera: the task object covers >= 0.3 % of the frame (12 px at 64²)."""
    core = tasks.make_sim(name, image_size=64, seed=2)
    renderer = mujoco.Renderer(core.model, 64, 64)
    renderer.enable_segmentation_rendering()
    try:
        for k in list(range(16)) + [None] * 4:
            core.set_variation(k)
            core.reset()
            renderer.update_scene(core.data, camera="wrist")
            seg = renderer.render()  # [64, 64, 2]: object id, object type
            geoms = seg[..., 0][seg[..., 1] == mujoco.mjtObj.mjOBJ_GEOM]
            share = np.mean(core.model.geom_bodyid[geoms] == core.model.body(_object(core)).id) * geoms.size / 64**2
            assert share >= 0.003, f"{name} variation {k}: object covers {share:.2%} of the wrist image"
    finally:
        renderer.close()


def test_pick_cube_success_needs_lift_and_grip():
    core = tasks.make_sim("pick_cube", image_size=16)
    core.set_variation(0)
    core.reset()
    assert not core.is_success()
    pos = core.data.body("cube").xpos.copy()
    core.set_free_body("cube", pos + [0, 0, 0.06])  # lifted but not held
    mujoco.mj_forward(core.model, core.data)
    assert not core.is_success()


def test_push_cube_success_is_inside_the_patch():
    core = tasks.make_sim("push_cube", image_size=16)
    for k in range(16):
        core.set_variation(k)
        core.reset()
        assert not core.is_success()  # never starts inside
        assert abs(np.linalg.norm(core.target_xy() - core.data.body("cube").xpos[:2]) - 0.12) < 1e-9
    tgt = core.target_xy()
    for offset, inside in (((0.045, -0.045), True), ((0.055, 0.0), False), ((0.0, -0.056), False)):
        core.set_free_body("cube", [tgt[0] + offset[0], tgt[1] + offset[1], 0.025])
        mujoco.mj_kinematics(core.model, core.data)
        assert core.is_success() == inside, offset
    core.set_variation(None)
    core.seed(0)
    targets = []
    for _ in range(20):
        core.reset()
        cube, tgt = core.data.body("cube").xpos[:2], core.target_xy()
        assert 0.10 - 1e-9 <= np.linalg.norm(tgt - cube) <= 0.15 + 1e-9 and not core.is_success()
        targets.append(tgt)
    assert np.ptp(np.array(targets), axis=0).min() > 0.1  # the target region moves between resets


def test_pick_fruit_variations_cover_every_fruit_twice():
    core = tasks.make_sim("pick_fruit", image_size=32)
    seen, colours = [], {}
    for k in range(16):
        core.set_variation(k)
        img = core.reset()["image"]["wrist"]
        seen.append(core.fruit)
        colours.setdefault(core.fruit, img.reshape(-1, 3).mean(0))  # [H, W, 3]: per channel
        # the other seven fruits wait under the table
        parked = [f for f in FRUITS if f != core.fruit]
        assert all(core.data.body(f).xpos[2] < -0.5 for f in parked)
        assert core.data.body(core.fruit).xpos[2] > 0.0
    assert sorted(seen) == sorted(FRUITS * 2)
    mean = np.array(list(colours.values()))
    gaps = [np.abs(a - b).max() for i, a in enumerate(mean) for b in mean[i + 1:]]
    assert min(gaps) > 0.3  # every fruit changes the wrist image's mean colour


def test_parked_bodies_are_out_of_play_and_come_back_whole():
    """Unused fruit wait parked: no contacts, no fall, not drawn; placed again they collide as built."""
    from tasks.sim import PARKED_GROUP

    core = tasks.make_sim("pick_fruit", image_size=32, seed=0)
    built = core.model.__copy__()  # collision and group settings as compiled
    m = core.model

    def geoms(name):
        b = m.body(name).id
        return slice(m.body_geomadr[b], m.body_geomadr[b] + m.body_geomnum[b])

    core.set_variation(0)
    core.reset()
    parked = [f for f in FRUITS if f != core.fruit]
    start = {f: core.data.body(f).xpos.copy() for f in parked}
    for _ in range(5):
        core.step(np.zeros(8, dtype=np.float32))
    parked_ids = {m.body(f).id for f in parked}
    touching = {m.geom_bodyid[g] for c in core.data.contact[:core.data.ncon] for g in (c.geom1, c.geom2)}
    assert not touching & parked_ids  # no contact involves a parked fruit
    for f in parked:
        assert np.abs(core.data.body(f).xpos - start[f]).max() < 1e-6  # gravity-compensated, at rest
        assert (m.geom_contype[geoms(f)] == 0).all() and (m.geom_group[geoms(f)] == PARKED_GROUP).all()
        assert m.body_gravcomp[m.body(f).id] == 1.0
    # the renderer's scene holds only the drawn geoms: none of a parked fruit's
    r = core.renderer.mujoco_renderer
    drawn = {int(r.scene.geoms[i].objid) for i in range(r.scene.ngeom)
             if r.scene.geoms[i].objtype == mujoco.mjtObj.mjOBJ_GEOM}
    assert not drawn & {g for f in parked for g in range(m.ngeom)[geoms(f)]}
    assert drawn & set(range(m.ngeom)[geoms(core.fruit)])
    # the next variation's fruit was parked; in play again it has its compiled settings and rests
    core.set_variation(1)
    core.reset()
    fruit = core.fruit
    assert fruit in parked
    for field in ("geom_contype", "geom_conaffinity", "geom_group"):
        np.testing.assert_array_equal(getattr(m, field)[geoms(fruit)], getattr(built, field)[geoms(fruit)])
    b = m.body(fruit).id
    assert (m.body_contype[b], m.body_conaffinity[b], m.body_gravcomp[b]) == (
        built.body_contype[b], built.body_conaffinity[b], built.body_gravcomp[b])
    z = core.data.body(fruit).xpos[2]
    for _ in range(5):
        core.step(np.zeros(8, dtype=np.float32))
    assert z > 0.0 and abs(core.data.body(fruit).xpos[2] - z) < 0.003  # on the table, held up by contacts
    assert m.body(fruit).id in {m.geom_bodyid[g] for c in core.data.contact[:core.data.ncon]
                                for g in (c.geom1, c.geom2)}


def test_pick_fruit_collect_is_balanced_despite_failures(tmp_path):
    """16 demos through the real collector with two sabotaged attempts: exactly 2 of each fruit."""
    from mvp_tr.data.episodes import collect_demos

    env = tasks.make_env("pick_fruit", image_size=16, seed=0)
    expert = tasks.expert("pick_fruit")(env)
    episodes = {"n": -1}
    failed = []

    def policy(tensordict):
        if env.core.steps == 0:
            episodes["n"] += 1
            if episodes["n"] in (1, 5):
                failed.append(env.core.fruit)
        if episodes["n"] in (1, 5):
            return zero_policy(tensordict)  # this attempt fails; its fruit must be drawn again
        return expert(tensordict)

    ds = collect_demos(env, policy, tmp_path / "fruit", 16, seed=0, progress=False)
    assert len(ds) == 16 and len(failed) == 2
    assert env.core.fruit_successes.tolist() == [2] * 8


def test_pick_sink_clutter_varies_and_never_overlaps():
    layouts = [clutter_layout(seed, (0.46, 0.0)) for seed in range(30)]
    assert clutter_layout(7, (0.46, 0.0)) == layouts[7]
    used = [tuple(sorted(n for n, p in lay.items() if p is not None)) for lay in layouts]
    assert len(set(used)) >= 4  # which pieces are in the sink varies
    assert len({lay["plate_a"] for lay in layouts}) == 30  # positions are continuous
    for lay in layouts:
        discs = [(np.array([0.46, 0.0]), 0.05)]
        for name, pose in lay.items():
            if pose is None:
                continue
            axis = np.array([np.cos(pose[2]), np.sin(pose[2])])
            for along, r in FOOTPRINT[_kind(name)]:
                c = np.array(pose[:2]) + along * axis
                assert np.all(np.abs(c - SINK_CENTRE) <= INNER - r + 1e-9)
                assert all(np.linalg.norm(c - c2) > r + r2 for c2, r2 in discs)
                discs.append((c, r))


def test_pick_sink_scene_rests_and_success_needs_bottle_above_rim():
    core = tasks.make_sim("pick_sink", image_size=16, seed=0)
    core.set_variation(3)
    core.reset()
    assert core.clutter_seed == 1003
    names = [core.model.body(i).name for i in range(core.model.nbody)]
    pieces = [n for n in names if n.startswith(("plate", "mug", "fork", "spoon", "knife"))]
    before = {n: core.data.body(n).xpos.copy() for n in pieces + ["bottle"]}
    for _ in range(5):
        core.step(np.zeros(8, dtype=np.float32))
    moved = max(np.linalg.norm(core.data.body(n).xpos - p) for n, p in before.items())
    assert moved < 0.003  # clutter and bottle were placed at rest
    assert abs(core.bottle_bottom() - 0.02) < 0.002 and not core.is_success()
    pos = core.data.body("bottle").xpos.copy()
    core.set_free_body("bottle", pos + [0, 0, RIM])  # above the rim, but not held
    mujoco.mj_forward(core.model, core.data)
    assert core.bottle_bottom() > RIM and not core.is_success()
    core.set_variation(None)
    seeds = set()
    for _ in range(5):
        core.reset()
        seeds.add(core.clutter_seed)
    assert len(seeds) == 5


def _run_core(core, expert, disturb=None) -> tuple[bool, list[str]]:
    """Run one episode on the core; ``disturb(core, expert)`` is called before every step."""
    phases = []
    for _ in range(core.max_steps):
        action = expert.act()
        phases.append(expert.phase)
        if disturb is not None:
            disturb(core, expert)
        _, _, terminated, truncated, _ = core.step(action)
        if terminated or truncated:
            return terminated, phases
    return False, phases


def test_pick_expert_regrasps_after_a_slip():
    core = tasks.make_sim("pick_cube", image_size=16)
    core.set_variation(5)
    core.reset()
    expert = tasks.expert("pick_cube")(core)
    dropped = []

    def drop(core, expert):  # the first time the cube is 1.5 cm up, it falls out of the hand 4 cm aside
        if expert.phase == "lift" and not dropped and core.data.body("cube").xpos[2] > 0.04:
            pos = core.data.body("cube").xpos
            core.set_free_body("cube", [pos[0], pos[1] + 0.04, 0.025])
            dropped.append(True)

    ok, phases = _run_core(core, expert, drop)
    assert dropped and "release" in phases and ok
    assert phases.index("release") < len(phases) - 1 - phases[::-1].index("approach")  # approached again


def test_push_expert_lines_up_again_after_the_cube_is_knocked_aside():
    core = tasks.make_sim("push_cube", image_size=16)
    core.set_variation(2)
    core.reset()
    expert = tasks.expert("push_cube")(core)
    knocked = []

    def knock(core, expert):  # once pushing, the cube jumps 4 cm sideways
        if expert.phase == "push" and expert.phase_steps >= 2 and not knocked:
            pos = core.data.body("cube").xpos.copy()
            tgt = core.target_xy()
            side = np.array([-(tgt - pos[:2])[1], (tgt - pos[:2])[0]])
            side = 0.04 * side / np.linalg.norm(side)
            core.set_free_body("cube", [pos[0] + side[0], pos[1] + side[1], 0.025])
            knocked.append(True)

    ok, phases = _run_core(core, expert, knock)
    assert knocked and "retreat" in phases and ok
