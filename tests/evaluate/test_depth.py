import numpy as np
import pytest

from stages.common.errors import DpsrInputError
from stages.evaluate.depth import depth_errors, evaluate_depth, inverse_to_depth


def test_depth_errors_known_case():
    gt = np.array([1.0, 2.0, 4.0])
    pred = np.array([1.1, 1.8, 4.0])
    e = depth_errors(pred, gt)
    assert e["abs_rel"] == pytest.approx((0.1 / 1 + 0.2 / 2 + 0) / 3)
    assert e["sq_rel"] == pytest.approx((0.01 / 1 + 0.04 / 2) / 3)
    assert e["l1"] == pytest.approx(0.1)
    assert e["rmse"] == pytest.approx(np.sqrt(0.05 / 3))


def test_scalings_and_validity():
    rng = np.random.default_rng(0)
    gt = [rng.uniform(1, 10, (6, 8)).astype(np.float32) for _ in range(3)]
    gt[0][0, 0] = 0.0  # invalid ground truth is never scored
    # Frame k predicted at scale 1/(k+1): median scaling recovers each frame, one sequence scale cannot.
    pred = [g / (k + 1) for k, g in enumerate(gt)]
    pred[0][0, 0] = 123.0
    med = evaluate_depth("m", ["a", "b", "c"], pred, gt, "median")
    assert max(med.per_frame["abs_rel"]) < 1e-6
    assert med.scales == pytest.approx([1, 2, 3], rel=1e-5)
    seq = evaluate_depth("m", ["a", "b", "c"], pred, gt, "sequence")
    assert len(set(np.round(seq.scales, 6))) == 1 and seq.mean("abs_rel") > 0.2
    consistent = evaluate_depth("m", ["a", "b", "c"], [g * 0.5 for g in gt], gt, "sequence")
    assert consistent.mean("abs_rel") < 1e-6 and consistent.scales[0] == pytest.approx(2.0)
    capped = evaluate_depth("m", ["a"], [gt[1]], [gt[1] * 1.1], "none", max_depth=5.0)
    assert capped.valid_fraction[0] < 1.0


def test_inverse_depth_resize_and_invalid():
    inv = np.full((3, 4), 0.5, np.float32)
    inv[0, 0] = 0.0
    d = inverse_to_depth(inv, (3, 4))
    assert d[0, 0] == 0 and d[1, 1] == pytest.approx(2.0)
    assert inverse_to_depth(np.full((3, 4), 0.25, np.float32), (6, 8)).shape == (6, 8)


def test_nothing_valid_is_an_input_error():
    with pytest.raises(DpsrInputError, match="no pixel"):
        evaluate_depth("m", ["a"], [np.zeros((2, 2))], [np.ones((2, 2))])
