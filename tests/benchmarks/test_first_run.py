"""benchmarks.first_run: the stages of one compare run add up to its wall time."""

import pytest

from benchmarks.first_run import stages


def test_stages_cover_the_run_once():
    res = {"timings": {"demos_s": 20.0, "train_s": 70.0, "evaluate_s": 10.0, "total_s": 100.0},
           "encoders": {"oracle_state": {"encoder_s": 0.0, "features_s": 0.0, "bc_s": 5.0},
                        "mae_sim": {"encoder_s": 3.0, "features_s": 12.0, "bc_s": 20.0},
                        "scratch_convnet": {"encoder_s": 0.1, "features_s": 0.0, "bc_s": 25.0}}}
    st = stages(112.0, res)
    assert st["process start and report"] == pytest.approx(12.0) and st["demos"] == 20.0
    assert st["mae_sim: features"] == 12.0 and "oracle_state: encoder" not in st  # zero stages are left out
    assert st["other (policies, checks)"] == pytest.approx(70.0 - 65.1)
    assert sum(st.values()) == pytest.approx(112.0)
