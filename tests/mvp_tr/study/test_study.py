"""Studies: clustered intervals and paired comparisons over seeds, pooling results.json, resumable cells, the report."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mvp_tr.core.errors import UserError
from mvp_tr.stats import (cluster_bootstrap, difference_from_counts, min_seeds_to_resolve, paired_difference,
                          pooled_from_counts, seed_count_warning, t_quantile, t_two_sided_p, wilson_interval)
from mvp_tr.study.cells import Cell, run_cells
from mvp_tr.results.groups import aggregate, load_results
from mvp_tr.reports.study import bars_figure, demos_to_reach, models_table, series, write_study_report


def _succ(k, n=16, shift=0):
    """k successes out of n, rotated by ``shift`` (which variations succeed)."""
    return [bool(x) for x in np.roll([True] * k + [False] * (n - k), shift)]


# ------------------------------------------------------------------ statistics
def test_one_seed_is_wilson_and_several_seeds_widen_with_seed_spread():
    one = cluster_bootstrap([_succ(12)])
    assert one["ci95"] == list(wilson_interval(12, 16)) and one["method"].startswith("Wilson")
    steady = cluster_bootstrap([_succ(8, shift=s) for s in range(3)])
    spread = cluster_bootstrap([_succ(2), _succ(8, shift=3), _succ(14, shift=5)])
    assert steady["success_rate"] == spread["success_rate"] == 0.5
    assert spread["per_seed"] == [2 / 16, 0.5, 14 / 16] and spread["n_seeds"] == 3
    assert spread["method"].startswith("t interval over per-seed rates")
    width = lambda r: r["ci95"][1] - r["ci95"][0]  # noqa: E731
    assert width(spread) > width(steady)  # seeds that disagree are less certain than one pooled binomial says
    assert spread["ci95"][0] < 0.5 < spread["ci95"][1]
    every = cluster_bootstrap([[True] * 9] * 3)  # 27 of 27: the seeds agree, which is not certainty
    assert every["ci95"][1] == 1.0 and every["ci95"][0] < 0.9
    assert cluster_bootstrap([_succ(2), _succ(8), _succ(14)]) == pooled_from_counts([2, 8, 14], 16)
    with pytest.raises(ValueError, match="same variations"):
        cluster_bootstrap([_succ(2), _succ(2, n=8)])


def test_paired_difference_is_seed_level_and_one_seed_is_about_the_policies():
    a = [_succ(15, shift=s) for s in range(3)]
    same = paired_difference(a, a)
    assert same["difference"] == 0.0 and same["p"] == 1.0 and not same["distinguishable"]
    assert same["ci95"][0] == -same["ci95"][1] < 0  # the binomial floor: agreeing seeds are not certainty
    far = paired_difference(a, [_succ(3, shift=s) for s in range(3)])
    assert far["distinguishable"] and far["ci95"][0] > 0 and far["difference"] == pytest.approx(0.75)
    assert far["method"].startswith("paired t over per-seed differences") and far["n_seeds"] == 3
    close = paired_difference(a, [_succ(14, shift=s) for s in range(3)])
    assert not close["distinguishable"] and close["ci95"][0] <= 0 <= close["ci95"][1]
    steady = paired_difference([_succ(9, shift=s) for s in range(3)], [_succ(8, shift=s) for s in range(3)])
    assert steady["p"] > 0.5 and not steady["distinguishable"]  # the same +1 on every seed is not infinitely sure
    # 48 pooled cells, 12 discordant all one way (McNemar over the cells: p = 0.0005), but one seed does it all
    lucky = paired_difference([_succ(16), _succ(4), _succ(4)], [_succ(4), _succ(4), _succ(4)])
    assert lucky["difference"] == pytest.approx(0.25) and not lucky["distinguishable"]
    few = paired_difference([_succ(4)], [_succ(0)])  # one seed, 4 of 16 one way: exact McNemar p = 0.125
    assert few["p"] == pytest.approx(0.125) and not few["distinguishable"] and few["ci95"][0] <= 0
    assert few["method"].startswith("exact McNemar over variations (one seed: about these two trained policies")
    for k in range(17):  # one seed: the interval excludes 0 exactly when McNemar's p < 0.05
        d = paired_difference([_succ(k)], [_succ(0)])
        assert (d["ci95"][0] > 0) == d["distinguishable"] and d["ci95"][1] == pytest.approx(k / 16)
    assert difference_from_counts([15, 15, 15], [3, 3, 3], 16) == far
    with pytest.raises(ValueError, match="one seed"):
        difference_from_counts([4], [0], 16)
    with pytest.raises(ValueError, match="same seeds x variations"):
        paired_difference(a, a[:2])


def test_t_distribution_and_what_a_seed_count_can_resolve():
    scipy_stats = pytest.importorskip("scipy.stats")
    t = np.array([0.0, 0.4, 1.3, 2.9, 7.0, 40.0])
    for df in (1, 2, 3, 4, 7, 12, 29):
        assert t_two_sided_p(t, df) == pytest.approx(2 * scipy_stats.t.sf(t, df), abs=1e-12)
        assert t_quantile(0.975, df) == pytest.approx(scipy_stats.t.ppf(0.975, df), abs=1e-9)
    assert min_seeds_to_resolve(variations=16) == 2 and min_seeds_to_resolve(0.2) == 6
    assert "one seed" in seed_count_warning(1) and "99 points" in seed_count_warning(2)
    assert seed_count_warning(8) is None
    with pytest.raises(ValueError, match="base"):
        min_seeds_to_resolve(0.8, base=0.2)


# ------------------------------------------------------------------ pooling results.json
def _doc(task="reach_block", demos=80, seed=0, config=None, split="test", **outcomes):
    return {"task": task, "demos": demos, "seed": seed, "variations": 16, "split": split, "camera": "wrist",
            "image_size": 224, "config": config if config is not None else {"controller": {"normalize_features": True},
                                                                          "bc": {"seed": seed}},
            "encoders": {a: {"name": a, "weights": "w", "successes": s} for a, s in outcomes.items()}}


def _write(root, name, doc):
    (root / name).mkdir(parents=True)
    (root / name / "results.json").write_text(json.dumps(doc))


def test_runs_that_differ_only_in_their_seed_pool_together(tmp_path):
    for s in range(3):
        _write(tmp_path, f"a{s}", _doc(seed=s, mae=_succ(14, shift=s), scratch=_succ(6, shift=s)))
    raw = {"controller": {"normalize_features": False}, "bc": {"seed": 0}}
    _write(tmp_path, "raw0", _doc(seed=0, config=raw, mae=_succ(1), scratch=_succ(6)))
    _write(tmp_path, "d20", _doc(demos=20, seed=0, mae=_succ(9), scratch=_succ(2)))
    _write(tmp_path, "val", _doc(seed=0, split="val", mae=_succ(5), scratch=_succ(5)))
    _write(tmp_path, "partial", _doc(seed=3, mae=_succ(10)))  # scratch missing at seed 3
    _write(tmp_path, "a0b", _doc(seed=0, mae=_succ(14), other=_succ(1)))  # seed 0 again: replaces a0 whole
    groups = aggregate(load_results(tmp_path))
    assert len(groups) == 4
    main = next(g for g in groups if g.demos == 80 and g.split == "test" and g.config["controller"]["normalize_features"])
    assert main.seeds == [0, 1, 2, 3] and main.aliases() == ["mae"]
    assert any("scratch ran at seeds [1, 2] only" in n for n in main.notes)  # a0b has none at seed 0
    assert any("seed 0 appears twice" in n and "a0b" in n for n in main.notes)
    assert len(main.paths) == 4 and not any(p.endswith("a0/results.json") for p in main.paths)  # seeds 0-3
    assert main.pooled("mae")["success_rate"] == pytest.approx((14 * 3 + 10) / 64)
    assert {g.split for g in groups} == {"test", "val"}


def test_models_table_has_the_layout_of_the_papers_concurrent_work_table():
    docs = []
    for alias, fam, params, k in (("r3m", "r3m", 23.5, 5), ("mae_b", "mae", 85.8, 15), ("mae_s", "mae", 21.7, 11)):
        docs.append({"task": "pick_fruit", "demos": 80, "seed": 0, "variations": 16, "config": {},
                     "encoders": {alias: {"name": alias, "family": fam, "params_m": params, "weights": "w",
                                          "successes": _succ(k)}}, "_path": alias})
    merged = {**docs[0], "encoders": {a: e for d in docs for a, e in d["encoders"].items()}}
    (g,) = aggregate([merged])
    assert models_table(g) == ["| model | supervision | params (M) | success (%) |", "|---|---|---|---|",
                               "| mae_s | image-only (MAE) | 21.7 | 68.8 |", "| r3m | video-text | 23.5 | 31.2 |",
                               "| mae_b | image-only (MAE) | 85.8 | 93.8 |"]


def test_load_results_errors_are_one_clear_line(tmp_path):
    with pytest.raises(UserError, match="no results.json under"):
        load_results(tmp_path)
    with pytest.raises(UserError, match="does not exist"):
        load_results(tmp_path / "nope")
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "results.json").write_text("{not json")
    with pytest.raises(UserError, match="not a readable results.json"):
        load_results(tmp_path)


# ------------------------------------------------------------------ resumable cells
def test_cells_are_resumable_and_a_crash_does_not_stop_the_sweep(tmp_path):
    calls = []

    def run(cell):
        calls.append(cell.name)
        if cell.config["demos"] == 2 and cell.config.get("crash"):
            raise RuntimeError("simulated crash")
        cell.run_dir.mkdir(parents=True, exist_ok=True)
        (cell.run_dir / "results.json").write_text(json.dumps({"task": "t", "variations": 1, "config_hash": cell.hash,
                                                               "encoders": {"a": {"successes": [True]}}}))

    cells = [Cell(f"d{n}", tmp_path / f"d{n}", {"demos": n, "crash": True, "progress": True}) for n in (1, 2, 3)]
    out = run_cells(cells, run, echo=lambda *_: None)
    assert out["done"] == ["d1", "d3"] and out["failed"] == [("d2", "RuntimeError: simulated crash")]
    assert "simulated crash" in (tmp_path / "d2" / "error.txt").read_text()
    calls.clear()
    again = [Cell(c.name, c.run_dir, {**c.config, "crash": False, "progress": False}) for c in cells]
    again[0] = Cell("d1", tmp_path / "d1", {"demos": 1, "crash": True, "progress": False})  # progress: same hash
    out = run_cells(again, run, echo=lambda *_: None)
    assert calls == ["d2", "d3"] and out["skipped"] == ["d1"]  # d3's config changed: recomputed


def test_a_damaged_results_json_of_a_cells_config_is_an_error_not_done(tmp_path):
    cell = Cell("d1", tmp_path / "d1", {"demos": 1})
    cell.run_dir.mkdir()
    doc = {"task": "t", "variations": 2, "config_hash": cell.hash, "encoders": {"a": {"successes": [True, "no"]}}}
    (cell.run_dir / "results.json").write_text(json.dumps(doc))
    with pytest.raises(UserError, match=r"results.json: encoder 'a', field 'successes': must be a list of 2 booleans"):
        cell.is_done()
    (cell.run_dir / "results.json").write_text(json.dumps({**doc, "config_hash": "another"}))
    assert not cell.is_done()  # another config's: not done (and not read)


# ------------------------------------------------------------------ report
def test_report_tables_curves_and_demos_needed(tmp_path):
    docs = []
    for s in range(3):
        for n, (m, b) in {20: (6, 4), 40: (10, 8), 80: (15, 9)}.items():
            docs.append({**_doc(demos=n, seed=s, mae=_succ(m, shift=s), base=_succ(b, shift=s + 5)), "_path": f"{n}/{s}"})
    groups = aggregate(docs)
    (curve,) = series(groups).values()
    assert [g.demos for g in curve] == [20, 40, 80]
    assert demos_to_reach(curve, "mae") == (pytest.approx(9 / 16), 40)  # base's 80-demo success, reached at 40
    assert demos_to_reach(curve, "base")[1] is None
    report = write_study_report(groups, tmp_path, title="t").read_text()
    assert "- mae: reaches the best other encoder's 80-demo success (56.2%) at 40 demos" in report
    assert "- base: does not reach the best other encoder's 80-demo success (93.8%) within 80 demos" in report
    assert "| default | 80 | mae | 93.8% (45/48) |" in report
    assert "| mae | ? | ? | 93.8 |" in report  # these docs record no family / params: shown as unknown
    assert "cannot be told apart" in report  # at 20 demos 6/16 vs 4/16 per seed, on other variations
    assert "McNemar p" not in report and "paired t over 3 seeds p = " in report  # no p over pooled cells
    assert "- mae − base: +37.5 points" in report
    assert "note: 3 seeds x 16 variations: no difference under 42 points" in report
    for png in ("success.png", "sample_complexity_reach_block.png"):
        assert (tmp_path / png).read_bytes()[:4] == b"\x89PNG"


def test_the_bars_legend_fits_the_figure_with_one_task_and_long_names():
    """One task and four long aliases: the legend row above the axes was wider than the figure and cut off."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    names = ["oracle_state", "mae_vit_small_sim", "mae_vit_small_random", "scratch_convnet_wide"]
    docs = [{**_doc(seed=s, **{n: _succ(8 + i, shift=s) for i, n in enumerate(names)}), "_path": str(s)} for s in range(3)]
    fig = bars_figure(aggregate(docs), {})
    FigureCanvasAgg(fig).draw()
    legend = fig.axes[0].get_legend().get_window_extent()
    assert 0 <= legend.x0 and legend.x1 <= fig.bbox.x1, (legend, fig.bbox)


def test_the_privileged_state_bound_is_no_contender_but_its_gap_is_reported(tmp_path):
    docs = [{**_doc(seed=s, oracle_state=_succ(16), mae=_succ(12, shift=s), scratch=_succ(4, shift=s)), "_path": str(s)}
            for s in range(3)]
    for d in docs:
        d["encoders"]["oracle_state"]["family"] = "oracle"
    (g,) = aggregate(docs)
    assert g.visual() == ["mae", "scratch"] and g.bounds() == ["oracle_state"]
    assert g.best() == "mae"  # the bound's 100 % is not "the best model"
    text = write_study_report([g], tmp_path, title="t").read_text()
    assert "best mae:" in text and "  - mae − scratch" in text and "  - oracle_state − " not in text
    assert "the bound oracle_state − mae" in text and "the bound oracle_state − scratch" in text
    assert "room for a representation: **unknown** (needs oracle_state and a random-weight ViT" in text


@pytest.mark.parametrize("counts, verdict", [
    ({"oracle_state": 16, "mae": 12, "rnd": 4, "scratch": 2}, "can rank"),
    ({"oracle_state": 16, "mae": 12, "rnd": 12, "scratch": 2}, "little room"),  # the bound leads the random ViT by 25
    ({"oracle_state": 16, "mae": 16, "rnd": 16, "scratch": 16}, "saturated"),
    ({"oracle_state": 16, "mae": 2, "rnd": 1, "scratch": 2}, "floored"),
    ({"mae": 12, "rnd": 4, "scratch": 2}, "unknown"),  # no bound run
])
def test_the_report_says_whether_a_task_leaves_room_for_a_representation(tmp_path, counts, verdict):
    docs = [{**_doc(seed=s, **{a: _succ(n, shift=s) for a, n in counts.items()}), "_path": str(s)} for s in range(3)]
    for d in docs:
        d["encoders"].get("oracle_state", {})["family"] = "oracle"
        d["encoders"]["rnd"].update(weights="random init (seed 0)", family="mae", trainable=False)
        d["encoders"]["scratch"].update(weights="random init (seed 0)", family="scratch", trainable=True)
    (g,) = aggregate(docs)
    assert g.random_weights() == ["rnd"]  # the CNN trained end to end is not a random-weight model
    room = g.room()
    assert room["verdict"] == verdict
    assert room["span"] == (min(counts[a] for a in ("mae", "rnd", "scratch")) / 16, max(counts[a] for a in ("mae", "rnd", "scratch")) / 16)
    if "oracle_state" in counts:
        assert room["gap"]["difference"] == pytest.approx((counts["oracle_state"] - counts["rnd"]) / 16)
    assert f"room for a representation: **{verdict}**" in write_study_report([g], tmp_path, title="t").read_text()


def test_evaluation_sets_pool_over_seeds_like_the_tasks_own_variations(tmp_path):
    """The probe's objects (results.json's ``eval_sets``) pooled over seeds, each model against the best on the set,
    seed by seed; the task's own variations are reported as before."""
    for s in range(3):
        doc = _doc(seed=s, mae=_succ(16), rnd=_succ(16))
        doc["eval_sets"] = {"blue_cube": {"env": [{"objects": "blue_cube"}],
                                          "encoders": {"mae": {"successes": _succ(2 + s)}, "rnd": {"successes": _succ(14)}}}}
        _write(tmp_path, f"s{s}", doc)
    (g,) = aggregate(load_results([tmp_path]))
    assert sorted(g.sets["blue_cube"]) == ["mae", "rnd"] and [sum(g.sets["blue_cube"]["mae"][s]) for s in g.seeds] == [2, 3, 4]
    text = write_study_report([g], tmp_path / "out").read_text()
    pooled = cluster_bootstrap([_succ(2 + s) for s in range(3)])
    assert f"| blue_cube | mae | {100 * pooled['success_rate']:.1f}% |" in text and "| 2 3 4 (of 16) |" in text
    d = paired_difference([_succ(14)] * 3, [_succ(2 + s) for s in range(3)])
    assert f"- blue_cube: rnd − mae: {100 * d['difference']:+.1f} points" in text and d["distinguishable"]
