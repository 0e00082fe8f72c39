"""Policy, BC trainer, checkpoints, the evaluation protocol and the report, on a fast fake task."""

import functools
import json
import warnings

import pytest
import torch
from tensordict.nn import TensorDictSequential
from torchrl.envs import SerialEnv

from encoders import EncoderModule
from mvp_tr.core import keys
from mvp_tr.config import BCConfig, ControllerConfig
from mvp_tr.bc.train import train_bc
from mvp_tr.core.runtime import flush_denormal
from mvp_tr.bc.saved import load_policy, load_policy_weights, read_policy_config, save_policy
from mvp_tr.core.checkpoint import CheckpointError, atomic_save
from mvp_tr.evaluate import Contender, evaluate_protocol
from mvp_tr.optim import param_groups
from mvp_tr.policy import MVPController, controller_of, make_policy
from mvp_tr.results.document import build_results, write_results
from mvp_tr.reports.run import plot_success, write_report
from mvp_tr.stats import mcnemar_exact, wilson_interval
from mvp_tr.testing import FakeEncoder, FakeReachEnv, fake_expert


SIZE = 16
DIM = 2 * SIZE  # the spatial FakeEncoder's feature width


def _encoder():
    return FakeEncoder(embed_dim=DIM, spatial=True)


def _demos(n=80, seed=0):
    env = FakeReachEnv(image_size=SIZE, seed=seed)
    eps = [env.rollout(env.max_steps, fake_expert(env), break_when_any_done=True) for _ in range(n)]
    return torch.cat(eps, 0)


@pytest.fixture(scope="module")
def demo_frames():
    frames = _demos()
    enc = _encoder()
    frames[keys.feature_key("wrist")] = enc(frames[keys.image_key("wrist")].movedim(-1, -3))  # [N,H,W,3] -> [N,3,H,W]
    return frames


def test_controller_architecture_is_the_papers():
    c = MVPController(ControllerConfig(feature_dim=384))
    linears = [m for m in c.mlp.modules() if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(256, 256), (256, 128), (128, 64), (64, 8)]
    assert sum(isinstance(m, torch.nn.SELU) for m in c.mlp.modules()) == 3
    assert (c.feature_proj.in_features, c.feature_proj.out_features) == (384, 128)
    assert (c.state_proj.in_features, c.state_proj.out_features) == (8, 128)


def test_bc_optimizer_decays_only_the_controllers_weight_matrices():
    policy = make_policy(ControllerConfig(feature_dim=16))
    decay, no_decay = param_groups(policy, 0.01)  # the rule train_bc uses (mvp_tr.optim)
    names = {id(p): n for n, p in policy.named_parameters()}
    assert {names[id(p)].rsplit(".", 1)[-1] for p in decay["params"]} == {"weight"}
    assert all(p.ndim == 2 for p in decay["params"]) and len(decay["params"]) == 6  # 2 projections + 4 MLP layers
    assert all(names[id(p)].endswith("bias") for p in no_decay["params"]) and no_decay["weight_decay"] == 0.0


def _flushing() -> bool:
    return torch.tensor([1e-40]).mul(1.0).item() == 0.0  # a float32 denormal reads as 0 when flushed


@pytest.mark.parametrize("flush_before", [False, True])
def test_flush_denormal_gives_the_previous_mode_back(flush_before):
    if not torch.set_flush_denormal(flush_before):
        pytest.skip("this CPU cannot flush denormals (no SSE3): runs on any x86-64 or ARM CPU where torch.set_flush_denormal returns True")
    try:
        with flush_denormal():
            assert _flushing()
        assert _flushing() is flush_before
        with pytest.raises(RuntimeError, match="inside"), flush_denormal():
            raise RuntimeError("inside")
        assert _flushing() is flush_before
    finally:
        torch.set_flush_denormal(False)


@pytest.mark.parametrize("flush_before", [False, True])
def test_train_bc_leaves_threads_denormal_mode_and_rng_as_it_found_them(demo_frames, flush_before):
    """One thread, flushed denormals and the seed hold while BC trains, and are undone when it returns or raises."""
    frames = demo_frames.select(keys.feature_key("wrist"), keys.STATE, keys.ACTION)[:128].contiguous()
    threads = torch.get_num_threads()
    inside = []
    policy = make_policy(ControllerConfig(feature_dim=DIM))
    controller_of(policy).register_forward_hook(
        lambda *_: inside.append((torch.get_num_threads(), _flushing(), torch.initial_seed())))
    try:
        torch.set_num_threads(2)
        torch.set_flush_denormal(flush_before)
        torch.manual_seed(123)
        rng = torch.get_rng_state()
        train_bc(policy, frames, BCConfig(epochs=2, warmup_epochs=0, batch_size=64, seed=7), progress=False)
        assert set(inside) == {(1, True, 7)}
        assert torch.get_num_threads() == 2 and _flushing() is flush_before and torch.equal(torch.get_rng_state(), rng)
        huge = frames.clone()
        huge["action"][0] = 1e30
        with pytest.raises(FloatingPointError, match="nothing was saved"):
            train_bc(policy, huge, BCConfig(epochs=3, warmup_epochs=0, lr=1e3, batch_size=len(huge), seed=7), progress=False)
        assert torch.get_num_threads() == 2 and _flushing() is flush_before and torch.equal(torch.get_rng_state(), rng)
    finally:
        torch.set_num_threads(threads)
        torch.set_flush_denormal(False)


def test_train_bc_same_seed_same_policy(demo_frames):
    frames = demo_frames.select(keys.feature_key("wrist"), keys.STATE, keys.ACTION)[:128].contiguous()
    runs = []
    for _ in range(2):
        torch.manual_seed(0)
        policy = make_policy(ControllerConfig(feature_dim=DIM))
        torch.manual_seed(99)  # the caller's RNG state does not matter: train_bc seeds its own batch order
        runs.append((train_bc(policy, frames, BCConfig(epochs=3, warmup_epochs=0, batch_size=32, seed=1), progress=False).epoch_losses,
                     policy.state_dict()))
    (la, a), (lb, b) = runs
    assert la == lb and all(torch.equal(a[k], b[k]) for k in a)


def test_train_bc_prints_no_warning_a_user_cannot_act_on(demo_frames):
    """torchrl's BCLoss warned on every construction about a target network BC does not have."""
    frames = demo_frames.select(keys.feature_key("wrist"), keys.STATE, keys.ACTION)[:64].contiguous()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        train_bc(make_policy(ControllerConfig(feature_dim=DIM)), frames,
                 BCConfig(epochs=1, warmup_epochs=0, batch_size=32), progress=False)
    assert not [w for w in caught if issubclass(w.category, UserWarning)], [str(w.message) for w in caught]


def test_bc_loss_falls_tenfold_and_policy_succeeds(demo_frames, tmp_path):
    torch.manual_seed(0)
    policy = make_policy(ControllerConfig(feature_dim=DIM))
    res = train_bc(policy, demo_frames, BCConfig(epochs=300, batch_size=64, warmup_epochs=10), out_dir=tmp_path,
                   progress=False)
    assert res.final_loss < res.first_loss / 10, res.epoch_losses[::10]
    assert (tmp_path / "model.safetensors").exists() and (tmp_path / "config.json").exists()
    # evaluate: the frozen encoder runs in front of the trained controller
    enc = EncoderModule(_encoder(), in_keys=[keys.image_key("wrist")], out_keys=[keys.feature_key("wrist")])
    contenders = {"bc": Contender(TensorDictSequential(enc, policy)), "zero": Contender(_Zero())}
    trials = evaluate_protocol(FakeReachEnv(image_size=SIZE, seed=1), contenders, variations=16, seed=3, progress=False)
    assert [t.variation for t in trials["bc"]] == list(range(16))
    assert sum(t.success for t in trials["bc"]) >= 13
    # N envs at once (3 workers: blocks of 3, a short last one) give the same trials, model by model per block
    batched = SerialEnv(3, functools.partial(FakeReachEnv, image_size=SIZE, seed=1))
    again = evaluate_protocol(batched, contenders, variations=16, seed=3, progress=False)
    for alias in contenders:
        assert [(t.variation, t.success, t.steps) for t in again[alias]] == \
            [(t.variation, t.success, t.steps) for t in trials[alias]]
    assert not any(t.success for t in again["zero"]) and {t.steps for t in again["zero"]} == {10}
    assert all(v is None for v in batched.variation)  # training resets restored on every worker


class _Zero(torch.nn.Module):
    def forward(self, td):
        td["action"] = torch.zeros(td.batch_size + (8,))
        return td


class _Recorder(torch.nn.Module):
    """Records (model, variation, first state) for every trial to check the protocol's order."""

    def __init__(self, name, log, env):
        super().__init__()
        self.name, self.log, self.env = name, log, env

    def forward(self, td):
        if self.env.t == 0:
            self.log.append((self.name, int(td[keys.VARIATION]), td[keys.STATE].clone(), self.env.target.clone()))
        td["action"] = torch.zeros(8)
        return td


def test_protocol_runs_all_models_per_variation_from_the_same_start():
    env, log = FakeReachEnv(max_steps=3), []
    contenders = {n: Contender(_Recorder(n, log, env)) for n in ("a", "b", "c")}
    out = evaluate_protocol(env, contenders, variations=4, seed=7, progress=False)
    assert [(n, v) for n, v, _, _ in log] == [(n, k) for k in range(4) for n in ("a", "b", "c")]
    for k in range(4):
        same = [e for e in log if e[1] == k]
        assert all(torch.equal(same[0][2], e[2]) and torch.equal(same[0][3], e[3]) for e in same)
    assert all(len(v) == 4 and not any(t.success for t in v) for v in out.values())
    assert env.variation is None  # training resets restored afterwards
    with pytest.raises(ValueError, match="variations must be an integer in \\[1, 16\\]"):
        evaluate_protocol(env, contenders, variations=17, progress=False)
    with pytest.raises(ValueError, match="variations"):
        evaluate_protocol(env, contenders, variations=0, progress=False)


def test_report_files(tmp_path):
    outcomes = {"mae": [True] * 12 + [False] * 4, "scratch": [False] * 10 + [True] * 6,
                "all": [True] * 16, "none": [False] * 16}  # rates 1 and 0 meet their interval bounds
    encs = {"mae": {"name": "mae_vit_tiny", "weights": "pretrained here on 100 sim frames, 1 epochs"},
            "scratch": {"name": "scratch_convnet", "weights": "random init (seed 0)"},
            "all": {"name": "x", "weights": "random init (seed 1)"}, "none": {"name": "y", "weights": "random init (seed 2)"}}
    res = build_results(task="reach_block", demos=20, seed=0, outcomes=outcomes, encoders=encs)
    write_results(res, tmp_path)
    write_report(res, tmp_path)
    png = plot_success(res, tmp_path)
    doc = json.loads((tmp_path / "results.json").read_text())
    assert doc["encoders"]["mae"]["success_rate"] == 0.75 and len(doc["encoders"]["mae"]["successes"]) == 16
    assert doc["variations"] == 16 and doc["encoders"]["scratch"]["ci95"][0] < 0.375 < doc["encoders"]["scratch"]["ci95"][1]
    md = (tmp_path / "report.md").read_text()
    assert "random init (seed 0)" in md and "75.0% (12/16)" in md
    assert png.stat().st_size > 1000 and png.read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(ValueError, match="same variations"):
        build_results(task="t", demos=1, seed=0, outcomes={"a": [True], "b": [True, False]}, encoders=encs)


def test_checkpoint_round_trip_and_wrong_architecture(demo_frames, tmp_path):
    policy = make_policy(ControllerConfig(feature_dim=DIM))
    train_bc(policy, demo_frames, BCConfig(epochs=2, warmup_epochs=0), out_dir=tmp_path, progress=False)
    again = load_policy(tmp_path)
    td = demo_frames[:5].select(keys.feature_key("wrist"), keys.STATE)
    torch.testing.assert_close(again(td.clone())["action"], policy(td.clone())["action"])
    other = make_policy(ControllerConfig(feature_dim=DIM, hidden=[512, 256, 128]))
    with pytest.raises(CheckpointError, match="another architecture"):
        load_policy_weights(other, tmp_path)
    atomic_save({"model": {}}, tmp_path / "junk.pt")
    with pytest.raises(CheckpointError, match="not a mvp_tr policy"):
        load_policy(tmp_path / "junk.pt")
    # the folder is plain safetensors + JSON: any tool reads it without this package
    import json

    from safetensors.torch import load_file

    config = json.loads((tmp_path / "config.json").read_text())
    assert config["controller"]["feature_dim"] == DIM and config["meta"]["bc"]["epochs"] == 2
    assert set(load_file(tmp_path / "model.safetensors")) == set(policy.state_dict())
    # weights of another save beside this config: refused, naming both hashes
    other_dir = tmp_path / "other"
    save_policy(other_dir, other)
    (tmp_path / "model.safetensors").write_bytes((other_dir / "model.safetensors").read_bytes())
    with pytest.raises(CheckpointError, match=r"is not the weights config.json was written with \(sha256 "):
        load_policy(tmp_path)
    (tmp_path / "model.safetensors").unlink()
    with pytest.raises(CheckpointError, match="has a config.json but no model.safetensors"):
        load_policy(tmp_path)


def test_feature_standardisation_statistics_switch_and_old_checkpoints(demo_frames, tmp_path, caplog):
    fk = keys.feature_key("wrist")
    frames = demo_frames.clone()
    frames[fk] = 50.0 + 0.01 * frames[fk]  # a large shared offset, small frame-to-frame variation
    policy = make_policy(ControllerConfig(feature_dim=DIM))  # on by default
    c = policy.module
    assert c.cfg.normalize_features
    res = train_bc(policy, frames, BCConfig(epochs=30, batch_size=64, warmup_epochs=2), out_dir=tmp_path,
                   progress=False)
    f = frames[fk].double()
    std = f.std(0, unbiased=False)
    floor = max(1e-3, 0.01 * float(std.median()))
    torch.testing.assert_close(c.feature_loc, f.mean(0).float())
    torch.testing.assert_close(c.feature_scale, std.clamp_min(floor).float())
    td = frames[:4].select(fk, keys.STATE)
    manual = c.mlp(torch.cat([c.feature_proj((td[fk] - c.feature_loc) / c.feature_scale),
                              c.state_proj((td[keys.STATE] - c.state_loc) / c.state_scale)], -1))
    torch.testing.assert_close(policy(td.clone())["action"], manual * c.action_scale + c.action_loc)
    torch.testing.assert_close(load_policy(tmp_path)(td.clone())["action"], policy(td.clone())["action"])
    # the same data with raw features (MVP) learns far less in the same epochs
    raw = make_policy(ControllerConfig(feature_dim=DIM, normalize_features=False))
    assert "feature_loc" not in raw.module.state_dict()
    res_raw = train_bc(raw, frames, BCConfig(epochs=30, batch_size=64, warmup_epochs=2), progress=False)
    assert res.final_loss < 0.3 * res_raw.final_loss, (res.final_loss, res_raw.final_loss)  # measured 0.05x
    # an old single-file policy.pt saved before the switch existed (no key, no buffers) still loads, with it
    # off, and with a warning that it is read for this release only
    ck = {"controller": read_policy_config(tmp_path)["controller"], "camera": "wrist", "end_to_end": False,
          "state_dict": raw.state_dict(), "meta": {}}
    ck["controller"].pop("normalize_features")
    atomic_save(ck, tmp_path / "old.pt")
    with caplog.at_level("WARNING", logger="mvp_tr.bc.train"):
        old = load_policy(tmp_path / "old.pt")
    assert any("old single-file policy" in r.getMessage() for r in caplog.records)
    assert not old.module.cfg.normalize_features
    load_policy_weights(make_policy(ControllerConfig(feature_dim=DIM, normalize_features=False)),
                        tmp_path / "old.pt")
    # an encoder inside the policy (end to end) has no fixed features: make_policy turns it off
    e2e = make_policy(ControllerConfig(feature_dim=DIM), encoder=_encoder())
    assert not controller_of(e2e).cfg.normalize_features
    with pytest.raises(ValueError, match="needs the training features"):
        c.set_statistics(frames[keys.STATE], frames[keys.ACTION])
    # a feature dimension constant in the demos gets 1 % of the median spread as its scale, not 1e-3
    small = MVPController(ControllerConfig(feature_dim=4))
    feats = torch.randn(200, 4, generator=torch.Generator().manual_seed(0)) * torch.tensor([1.0, 1.0, 1.0, 0.0]) + 5
    small.set_statistics(torch.randn(200, 8), torch.randn(200, 8), feature=feats)
    std = feats.double().std(0, unbiased=False)
    assert small.feature_scale[3].item() == pytest.approx(0.01 * float(std.median()), rel=1e-5)
    torch.testing.assert_close(small.feature_scale[:3], std[:3].float())


def test_bc_rejects_nan_and_missing_keys(demo_frames):
    policy = make_policy(ControllerConfig(feature_dim=DIM))
    with pytest.raises(KeyError, match="lacks"):
        train_bc(policy, demo_frames.exclude(keys.feature_key("wrist")), BCConfig(epochs=1, warmup_epochs=0), progress=False)
    bad = demo_frames.select(keys.feature_key("wrist"), keys.STATE, keys.ACTION).contiguous()
    bad["action"][0, 0] = float("nan")
    with pytest.raises(ValueError, match="action.*NaN"):
        train_bc(policy, bad, BCConfig(epochs=1, warmup_epochs=0, batch_size=len(bad)), progress=False)
    huge = demo_frames.select(keys.feature_key("wrist"), keys.STATE, keys.ACTION).contiguous()
    huge["action"][0] = 1e30
    with pytest.raises(FloatingPointError, match="nothing was saved"):
        train_bc(policy, huge, BCConfig(epochs=3, warmup_epochs=0, lr=1e3, batch_size=len(huge)), progress=False)


def test_wilson_and_mcnemar():
    assert wilson_interval(0, 16)[0] == 0.0 and wilson_interval(16, 16)[1] == 1.0
    assert all(wilson_interval(0, n)[0] == 0.0 and wilson_interval(n, n)[1] == 1.0 for n in range(1, 40))
    lo, hi = wilson_interval(12, 16)
    assert lo == pytest.approx(0.5050, abs=1e-3) and hi == pytest.approx(0.8982, abs=1e-3)
    assert mcnemar_exact([True] * 16, [True] * 16) == 1.0
    assert mcnemar_exact([True] * 8 + [False] * 8, [False] * 16) == pytest.approx(2 / 256)
    with pytest.raises(ValueError):
        wilson_interval(3, 2)
