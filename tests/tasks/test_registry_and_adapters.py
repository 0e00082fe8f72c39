"""Task registry, torchrl/gymnasium adapters, variations and the scripted experts."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

import tasks
from mvp_tr.core import keys

CAMERA_SETS = [("wrist",), ("table",), ("wrist", "table")]


def zero_policy(tensordict):  # torchrl reads a policy's argument names: keep "tensordict"
    return tensordict.set("action", torch.zeros(8))


def _first_image(name, k, seed, cam="wrist", size=64):
    env = tasks.make_env(name, cameras=(cam,), image_size=size, seed=seed)
    env.set_variation(k)
    img = env.reset()[keys.image_key(cam)].clone()
    env.close()
    return img


def test_registry_lists_reach_block_and_gym_id():
    import gymnasium

    from mvp_tr.core.gym_ids import BUILTIN_TASKS

    assert "reach_block" in tasks.list_tasks()
    assert tasks.gym_id("reach_block") == "mvp_tr/ReachBlock-v0"
    assert set(BUILTIN_TASKS) <= set(tasks.list_tasks())
    for name in tasks.list_tasks():  # each id's TimeLimit is the task's own step limit
        assert gymnasium.spec(tasks.gym_id(name)).max_episode_steps == tasks.task_class(name).default_max_steps, name


def test_a_harder_variant_names_the_task_it_varies_which_stays_registered():
    variants = {t: tasks.task_class(t).variant_of for t in tasks.list_tasks() if tasks.task_class(t).variant_of}
    assert variants == {"close_fridge_wide": "close_fridge", "allegro_reach_wide": "allegro_reach",
                        "allegro_flip_wide": "allegro_flip", "allegro_flip_target": "allegro_flip"}
    for variant, base in variants.items():
        assert base in tasks.list_tasks() and tasks.task_class(base).variant_of is None
        assert issubclass(tasks.task_class(variant), tasks.task_class(base))  # the same scene, objects and expert
        assert tasks.task_class(variant).embodiment == tasks.task_class(base).embodiment


def test_unknown_task_and_option_raise_value_error():
    with pytest.raises(ValueError, match=r"unknown task 'no_such_task'.*reach_block"):
        tasks.make_env("no_such_task")
    with pytest.raises(ValueError, match="unknown task"):
        tasks.expert("no_such_task")
    with pytest.raises(ValueError, match="max_dleta"):
        tasks.make_env("reach_block", max_dleta=0.1)
    with pytest.raises(ValueError, match="cameras"):
        tasks.make_env("reach_block", cameras=("front",))


@pytest.mark.parametrize("name", tasks.list_tasks())
@pytest.mark.parametrize("cameras", CAMERA_SETS, ids="+".join)
def test_check_env_specs(name, cameras):
    env = tasks.make_env(name, cameras=cameras, image_size=48, seed=0)
    check_env_specs(env, seed=0)
    td = env.reset()
    for cam in cameras:
        img = td[keys.image_key(cam)]
        assert img.dtype == torch.uint8 and img.shape == (48, 48, 3)
        assert img.float().std() > 5  # a real rendering, not a blank frame
    assert set(td["observation", "image"].keys()) == set(cameras)
    n = tasks.task_class(name).state_dim  # 7 joints + gripper for the xArm7, 16 joints for the Allegro hand
    assert n == (8 if issubclass(tasks.task_class(name), tasks.ArmTask) else 16)
    assert td[keys.STATE].dtype == torch.float32 and td[keys.STATE].shape == (n,)
    assert td[keys.VARIATION].dtype == torch.int64 and td[keys.VARIATION].item() == keys.RANDOM_VARIATION
    assert env.action_spec.shape == (n,) and env.state_dim == n and env.action_dim == n
    assert env.num_variations == 16 and env.task_name == name and env.cameras == cameras
    env.close()


def test_action_spec_is_the_per_step_cap_and_state_is_joints_plus_gripper():
    env = tasks.make_env("reach_block", image_size=32, max_delta=0.05, gripper_max_delta=0.2, seed=0)
    assert torch.allclose(env.action_spec.space.high, torch.tensor([0.05] * 7 + [0.2]))
    env.set_variation(0)
    state = env.reset()[keys.STATE]
    assert torch.allclose(state[:7], torch.as_tensor(tasks.robots.HOME, dtype=torch.float32), atol=1e-6)
    assert state[7] == 0.0  # gripper open at reset
    td = env.reset()
    for _ in range(4):  # close the gripper: +0.2 per step
        td["action"] = torch.tensor([0.0] * 7 + [0.2])
        td = env.step(td)["next"]
    assert 0.6 < td[keys.STATE][7] <= 1.0


@pytest.mark.parametrize("name", tasks.list_tasks())
def test_variation_determinism(name):
    a = _first_image(name, 5, seed=0)
    b = _first_image(name, 5, seed=0)
    c = _first_image(name, 6, seed=0)
    assert torch.equal(a, b)
    assert (a.float() - c.float()).abs().mean() > 0.1
    env = tasks.make_env(name, image_size=32, seed=1)
    env.set_variation(5)
    assert env.reset()[keys.VARIATION].item() == 5
    env.set_variation(None)
    assert env.reset()[keys.VARIATION].item() == -1


def test_random_resets_are_seeded_and_vary_robot_and_object():
    env = tasks.make_env("reach_block", image_size=32, seed=3)
    states = [env.reset()[keys.STATE] for _ in range(3)]
    blocks = [env.core.data.body("block").xpos.copy()]
    env.reset()
    blocks.append(env.core.data.body("block").xpos.copy())
    assert not torch.equal(states[0], states[1])
    assert np.abs(states[0][:7].numpy() - tasks.robots.HOME).max() <= 0.1 + 1e-6
    assert np.linalg.norm(blocks[0] - blocks[1]) > 1e-3
    env2 = tasks.make_env("reach_block", image_size=32, seed=3)
    assert torch.equal(env2.reset()[keys.STATE], states[0])
    env3 = tasks.make_env("reach_block", image_size=32, seed=4)
    assert not torch.equal(env3.reset()[keys.STATE], states[0])


@pytest.mark.parametrize("bad", [16, -1, 1.5, "3", True, 100])
def test_set_variation_out_of_range(bad):
    env = tasks.make_env("reach_block", image_size=32)
    with pytest.raises(ValueError, match="variation"):
        env.set_variation(bad)


def test_episode_truncates_at_step_limit():
    env = tasks.make_env("reach_block", image_size=32, max_steps=3, seed=0)
    env.set_variation(0)
    td = env.rollout(10, policy=zero_policy)
    assert td.shape == (3,)
    assert td["next", "truncated"][-1].item() and not td["next", "terminated"][-1].item()
    assert not td["next", "done"][:-1].any()
    assert env.max_steps == 3 and tasks.make_env("reach_block", image_size=32).max_steps == 50


def _expert_success(env, policy, n):
    wins, lengths = 0, []
    for _ in range(n):
        td = env.rollout(env.max_steps, policy=policy)
        wins += bool(td["next", keys.SUCCESS].any())
        lengths.append(td.shape[0])
    return wins, lengths


@pytest.mark.parametrize("resets", [20, pytest.param(100, marks=pytest.mark.slow)])
@pytest.mark.parametrize("name", tasks.list_tasks())
def test_expert_variations_and_random_resets(name, resets):  # python -m tasks.verify: 3 seeds x 100 resets
    env = tasks.make_env(name, image_size=32, seed=0)
    policy = tasks.expert(name)(env)
    per_variation = []
    for k in range(16):
        env.set_variation(k)
        td = env.rollout(env.max_steps, policy=policy)
        per_variation.append(bool(td["next", keys.SUCCESS].any()))
        if per_variation[-1]:  # success terminates the episode with reward 1
            assert td["next", "terminated"][-1].item() and td["next", "reward"][-1].item() == 1.0
    assert sum(per_variation) >= 15, per_variation
    env.set_variation(None)
    wins, _ = _expert_success(env, policy, resets)
    assert wins >= 0.95 * resets, f"{name} expert: {wins}/{resets} random resets"
    # the expert acts only through the capped interface: the safety layer never had to intervene
    assert env.safety.counts["delta_clipped"] == 0 and env.safety.counts["bad_shape"] == 0


def test_expert_success_is_measured_not_assumed():
    """A do-nothing policy must fail the same check the expert passes."""
    env = tasks.make_env("reach_block", image_size=32, seed=0)
    wins, _ = _expert_success(env, zero_policy, 5)
    assert wins == 0


def test_reach_block_success_radius():
    core = tasks.make_sim("reach_block", image_size=32)
    core.set_variation(0)
    core.reset()
    assert not core.is_success()  # home pose: the TCP is ~30 cm above the block
    top = core.block_top()
    assert abs(top[2] - 0.05) < 1e-6
    dist = np.linalg.norm(core.tcp_pos() - top)
    assert dist > 0.2


def test_gymnasium_make_and_step():
    import gymnasium

    env = gymnasium.make("mvp_tr/ReachBlock-v0", cameras=("wrist", "table"), image_size=32)
    assert env.spec.max_episode_steps == 50 == env.unwrapped.core.max_steps
    obs, info = env.reset(seed=0, options={"variation": 2})
    assert env.observation_space.contains(obs)
    assert obs["variation"].tolist() == [2] and obs["image"]["table"].shape == (32, 32, 3)
    policy = tasks.expert("reach_block")(env)
    for _ in range(50):
        obs, reward, terminated, truncated, info = env.step(policy.act())
        if terminated or truncated:
            break
    assert terminated and info["success"] and reward == 1.0
    obs, reward, terminated, truncated, info = env.step(np.full(8, np.nan, dtype=np.float32))
    assert info["safety_violation"]
    env.close()


def test_render_quality_high_differs_from_fast():
    fast = tasks.make_env("reach_block", cameras=("table",), image_size=64, seed=0)
    high = tasks.make_env("reach_block", cameras=("table",), image_size=64, seed=0, render_quality="high")
    fast.set_variation(0)
    high.set_variation(0)
    a, b = fast.reset()[keys.image_key("table")], high.reset()[keys.image_key("table")]
    assert (a.float() - b.float()).abs().mean() > 1.0  # shadows/skybox/multisampling changed the frame
    with pytest.raises(ValueError, match="render_quality"):
        tasks.make_env("reach_block", render_quality="ultra")
