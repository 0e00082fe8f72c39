"""tasks.envs.from_gymnasium: a gymnasium MuJoCo env (Reacher-v5, InvertedPendulum-v5) under the pipeline's keys."""

import numpy as np
import pytest
import torch

from tasks.envs.from_gymnasium import ExternalConfig, GymAdapter, make_gym_env, variation_seed


def reached(obs, info):  # Reacher-v5: obs[8:10] is fingertip - target (m); module level, so workers can pickle it
    return bool(np.abs(obs[8:10]).max() < 0.01)


def _still(tensordict):  # torchrl reads a policy's argument names: keep "tensordict"
    return tensordict.set("action", torch.zeros(2))


def _reacher(**kw):
    return make_gym_env("Reacher-v5", camera="table", image_size=kw.pop("image_size", 32), state=slice(0, 4),
                        success=reached, **kw)


def test_specs_keys_and_frames_at_the_configured_size():
    from torchrl.envs.utils import check_env_specs

    env = _reacher(image_size=48, seed=0)  # Reacher renders 480 x 480: resized to 48
    check_env_specs(env, seed=0)
    td = env.reset()
    assert td["observation", "image", "table"].shape == (48, 48, 3) and td["observation", "image", "table"].dtype == torch.uint8
    assert td["observation", "state"].shape == (4,) and env.action_spec.shape == (2,)
    assert td["variation"].item() == -1 and int(td["observation", "image", "table"].float().std()) > 5  # a real frame
    env.set_variation(0)  # a fixed start, and no motion: the fingertip stays away from the target
    rollout = env.rollout(100, policy=_still)
    assert rollout.shape[0] == 50  # Reacher's own 50-step time limit ends the episode (truncated)
    assert bool(rollout["next", "truncated"][-1]) and not rollout["next", "success"].any()


def test_state_is_the_chosen_slice_of_the_observation():
    core = GymAdapter("Reacher-v5", ExternalConfig(cameras=("wrist",), image_size=16), state=[8, 9], success=reached)
    obs = core.reset()
    assert core.state_dim == 2
    np.testing.assert_allclose(obs["state"], np.asarray(core.env_obs[8:10], dtype=np.float32))


def test_fixed_variations_are_reproducible_and_apart_from_training_resets():
    a, b = _reacher(), _reacher()
    starts = {}
    for split, n in (("test", 16), ("val", 9)):
        for k in range(n):
            a.set_variation(k, split=split)
            b.set_variation(k, split=split)
            ta, tb = a.reset(), b.reset()
            assert torch.equal(ta["observation", "state"], tb["observation", "state"])
            assert torch.equal(ta["observation", "image", "table"], tb["observation", "image", "table"])
            assert a.core.start == variation_seed(k, split)
            starts[(split, k)] = tuple(a.core.env_obs.round(6))
    assert len(set(starts.values())) == 25  # 25 distinct start states
    a.set_variation(None)
    a.set_seed(3)
    first = [a.reset()["observation", "state"] for _ in range(5)]
    a.set_seed(3)
    again = [a.reset()["observation", "state"] for _ in range(5)]
    assert all(torch.equal(x, y) for x, y in zip(first, again))  # seeded training resets reproduce
    assert a.reset()["variation"].item() == -1
    seeds = set()
    for _ in range(200):
        a.core.reset()
        seeds.add(a.core.start)
    assert not seeds & {variation_seed(k, s) for s, n in (("test", 16), ("val", 9)) for k in range(n)}


def test_success_function_ends_the_episode_and_info_success_is_required_without_one():
    env = make_gym_env("Reacher-v5", camera="table", image_size=16, success=lambda obs, info: True)
    td = env.rollout(10)
    assert td.shape[0] == 1 and bool(td["next", "success"][0]) and bool(td["next", "terminated"][0])
    core = GymAdapter("InvertedPendulum-v5", ExternalConfig(cameras=("table",), image_size=16))
    core.reset()
    with pytest.raises(ValueError, match=r"info has no 'success'.*success=lambda obs, info"):
        core.step(np.zeros(1))


def test_nan_and_misshaped_actions_are_held_and_out_of_range_actions_clipped():
    core = GymAdapter("InvertedPendulum-v5", ExternalConfig(cameras=("table",), image_size=16),
                      success=lambda obs, info: False)
    core.reset()
    _, _, _, _, info = core.step(np.array([5.0]))  # the box is [-3, 3]
    assert info["safety"].delta_clipped and not info["safety_violation"] and core._last_command[0] == 3.0
    _, _, _, _, info = core.step(np.array([np.nan]))
    assert info["safety"].rejected and info["safety_violation"] and core._last_command[0] == 0.0
    _, _, _, _, info = core.step(np.zeros(3))
    assert info["safety"].rejected and core.safety.counts["bad_shape"] == 1 and core.safety.counts["nonfinite"] == 1
    core.reset()
    assert not core.safety.episode_flagged


def test_an_asymmetric_action_box_is_the_action_spec():
    import functools

    import gymnasium
    from gymnasium.wrappers import RescaleAction
    from torchrl.envs.utils import check_env_specs

    make = functools.partial(lambda: RescaleAction(gymnasium.make("Reacher-v5", render_mode="rgb_array"), 0.0, 1.0))
    env = make_gym_env(make, camera="wrist", image_size=16, success=reached, seed=0)
    assert env.action_spec.space.low.tolist() == [0.0, 0.0] and env.action_spec.space.high.tolist() == [1.0, 1.0]
    check_env_specs(env, seed=0)
    td = env.reset()
    td["action"] = torch.tensor([-1.0, 2.0])
    env.step(td)
    assert env.core._last_command.tolist() == [0.0, 1.0]


def test_bad_inputs_fail_with_one_clear_error():
    with pytest.raises(ValueError, match="one camera name"):
        GymAdapter("Reacher-v5", ExternalConfig(cameras=("wrist", "table")))
    with pytest.raises(ValueError, match="cameras=.*invalid"):
        make_gym_env("Reacher-v5", camera="front")
    with pytest.raises(ValueError, match="render_mode='rgb_array'"):
        import gymnasium

        GymAdapter(lambda: gymnasium.make("Reacher-v5"))
    with pytest.raises(ValueError, match="state=.*slice"):
        GymAdapter("Reacher-v5", state="qpos")
    with pytest.raises(TypeError, match="gymnasium id or a function"):
        GymAdapter(42)


def test_own_demos_go_through_the_episode_format_and_back(tmp_path):
    from mvp_tr.core import keys
    from mvp_tr.data import EpisodeDataset, EpisodeWriter

    env = _reacher(seed=0)

    def demo_policy(td):  # any source of actions: teleoperation, another project's controller ...
        return td.set("action", torch.tensor([0.5, -0.5]))

    with EpisodeWriter(tmp_path / "demos", meta={"task": "Reacher-v5", "source": "user demos"}) as writer:
        for _ in range(2):
            writer.add(env.rollout(20, demo_policy, break_when_any_done=True))
    ds = EpisodeDataset(tmp_path / "demos")
    frames = ds.frames(keys=[keys.image_key("table"), keys.STATE, keys.ACTION])
    assert len(ds) == 2 and frames.shape[0] == 40 and ds.cameras == ["table"]
    assert frames[keys.image_key("table")].shape[1:] == (32, 32, 3)
    assert torch.equal(frames[keys.ACTION][0], torch.tensor([0.5, -0.5]))


def near(obs, info):  # fingertip within 10 cm of the target: some starts reach it in a few steps, some never
    return bool(np.abs(obs[8:10]).max() < 0.1)


@pytest.mark.slow
def test_batched_workers_run_the_protocol_trials():
    from tensordict.nn import TensorDictModule

    from mvp_tr.evaluate import Contender, evaluate_protocol

    torch.manual_seed(0)
    linear = torch.nn.Linear(4, 2)  # a fixed deterministic policy: state -> action
    policy = Contender(TensorDictModule(linear, in_keys=[("observation", "state")], out_keys=["action"]))
    trials = {}
    for num_envs in (None, 2):  # one env, then 2 spawned workers (variations 0-1, then 2-3)
        env = make_gym_env("Reacher-v5", camera="table", image_size=16, state=slice(0, 4), success=near,
                           num_envs=num_envs, seed=0)
        try:
            trials[num_envs] = evaluate_protocol(env, {"lin": policy}, variations=4, seed=0, progress=False,
                                                 max_steps=30)["lin"]
        finally:
            env.close()
    one, two = ([(t.variation, t.success, t.steps) for t in trials[n]] for n in (None, 2))
    assert [v for v, _, _ in two] == [0, 1, 2, 3]
    assert two == one  # fixed variations are deterministic: the workers give the single env's trials
    assert {s for _, s, _ in one} == {True, False}  # the comparison sees both outcomes and varying lengths
