"""NOCS protocol: IoU, pose errors, matching and AP against analytic and hand-computed cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gpv_pose_core.categories import category_by_name
from gpv_pose_core.evaluation import nocs_metrics as nm


def _rot_y(degrees: float) -> np.ndarray:
    a = math.radians(degrees)
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def _rot_x(degrees: float) -> np.ndarray:
    a = math.radians(degrees)
    return np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])


def _rt(rotation: np.ndarray, translation, scale: float = 1.0) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = scale * np.asarray(rotation)
    out[:3, 3] = translation
    return out


def _loop_quirk_iou(rt1, s1, rt2, s2) -> float:
    """The reference's asymmetric IoU written out corner by corner (independent of nm)."""

    def corners(rt, s):
        pts = []
        for sy in (1, -1):
            for sx in (1, -1):
                for sz in (1, -1):
                    local = np.array([sx * s[0] / 2, sy * s[1] / 2, sz * s[2] / 2, 1.0])
                    pts.append((rt @ local)[:3])
        return pts  # 8 points

    c1, c2 = corners(rt1, s1), corners(rt2, s2)
    # Per corner: max / min over its x, y, z (the quirk).
    max1, min1 = [max(p) for p in c1], [min(p) for p in c1]
    max2, min2 = [max(p) for p in c2], [min(p) for p in c2]
    diffs = [min(max1[k], max2[k]) - max(min1[k], min2[k]) for k in range(8)]
    inter = 0.0 if min(diffs) < 0 else float(np.prod(diffs))
    vol1 = float(np.prod([max1[k] - min1[k] for k in range(8)]))
    vol2 = float(np.prod([max2[k] - min2[k] for k in range(8)]))
    return inter / (vol1 + vol2 - inter)


SIZE = np.array([0.1, 0.2, 0.3])
T0 = np.array([0.05, -0.02, 0.8])


# ------------------------------------------------------------------------------------ IoU


@pytest.mark.parametrize("corrected", [False, True])
def test_identical_boxes_have_iou_one(corrected):
    rotation = _rot_x(20) @ _rot_y(50)
    rt = _rt(rotation, T0)[None]
    iou = nm.iou_3d(rt, SIZE[None], rt, SIZE[None], np.array([False]), corrected=corrected)
    assert iou.shape == (1, 1)
    assert iou[0, 0] == pytest.approx(1.0, abs=1e-12)


def test_corrected_iou_of_box_shifted_by_half_its_extent():
    # Axis-aligned, shifted along x by half the x extent: overlap = half a box, union 1.5 boxes.
    gt = _rt(np.eye(3), T0)[None]
    pred = _rt(np.eye(3), T0 + [SIZE[0] / 2, 0, 0])[None]
    iou = nm.iou_3d(pred, SIZE[None], gt, SIZE[None], np.array([False]), corrected=True)
    assert iou[0, 0] == pytest.approx(0.5 / 1.5, abs=1e-12)
    # Shifted by the full extent: touching, no overlap.
    far = _rt(np.eye(3), T0 + [SIZE[0], 0, 0])[None]
    assert nm.iou_3d(far, SIZE[None], gt, SIZE[None], False, corrected=True)[0, 0] == 0.0


def test_quirk_iou_matches_corner_loop_and_differs_from_corrected():
    rng = np.random.default_rng(3)
    gt = _rt(np.eye(3), T0)[None]
    pred = _rt(np.eye(3), T0 + [SIZE[0] / 2, 0, 0])[None]
    quirk = nm.iou_3d(pred, SIZE[None], gt, SIZE[None], False)[0, 0]
    assert quirk == pytest.approx(_loop_quirk_iou(pred[0], SIZE, gt[0], SIZE), abs=1e-12)
    assert abs(quirk - 1.0 / 3.0) > 0.05  # the quirk really changes the number
    for _ in range(5):
        r1 = _rot_y(rng.uniform(0, 360)) @ _rot_x(rng.uniform(-30, 30))
        s1, s2 = rng.uniform(0.05, 0.3, 3), rng.uniform(0.05, 0.3, 3)
        rt1 = _rt(r1, T0 + rng.normal(0, 0.03, 3))
        rt2 = _rt(np.eye(3), T0)
        ours = nm.iou_3d(rt1[None], s1[None], rt2[None], s2[None], False)[0, 0]
        assert ours == pytest.approx(_loop_quirk_iou(rt1, s1, rt2, s2), abs=1e-9)


def test_symmetric_iou_of_bottle_rotated_about_y():
    gt = _rt(np.eye(3), T0)[None]
    # 36 degrees is two of the twenty symmetry steps: the best spin undoes it exactly.
    pred = _rt(_rot_y(36), T0)[None]
    sym = nm.iou_3d(pred, SIZE[None], gt, SIZE[None], np.array([True]))[0, 0]
    plain = nm.iou_3d(pred, SIZE[None], gt, SIZE[None], np.array([False]))[0, 0]
    assert sym == pytest.approx(1.0, abs=1e-9)
    assert plain < 0.99
    expected_plain = _loop_quirk_iou(pred[0], SIZE, gt[0], SIZE)
    assert plain == pytest.approx(expected_plain, abs=1e-12)


def test_scale_inside_rt_gives_the_same_iou_as_metric_scales():
    rng = np.random.default_rng(5)
    rotation = _rot_y(30) @ _rot_x(10)
    size = rng.uniform(0.05, 0.3, 3)
    nocs_scale = float(np.linalg.norm(size))
    metric = nm.iou_3d(
        _rt(rotation, T0)[None], size[None], _rt(np.eye(3), T0 + 0.01)[None], SIZE[None], False
    )
    normalised = nm.iou_3d(
        _rt(rotation, T0, nocs_scale)[None],
        (size / nocs_scale)[None],
        _rt(np.eye(3), T0 + 0.01, 2.0)[None],
        (SIZE / 2.0)[None],
        False,
    )
    assert normalised[0, 0] == pytest.approx(metric[0, 0], abs=1e-12)


# ------------------------------------------------------------------------------ pose errors


def test_rotation_error_analytic_cases():
    gt = _rt(np.eye(3), T0)[None]
    pred = np.stack(
        [
            _rt(_rot_y(36), T0),  # spin about y only
            _rt(_rot_x(10), T0 + [0.03, 0.0, 0.04]),  # tilt 10 deg, shift 5 cm
        ]
    )
    full = nm.pose_errors(pred, gt, np.array([False]))
    y_only = nm.pose_errors(pred, gt, np.array([True]))
    assert full.shape == (2, 1, 2)
    assert full[0, 0, 0] == pytest.approx(36.0, abs=1e-6)
    assert y_only[0, 0, 0] == pytest.approx(0.0, abs=1e-6)
    assert full[1, 0, 0] == pytest.approx(10.0, abs=1e-6)
    assert y_only[1, 0, 0] == pytest.approx(10.0, abs=1e-6)  # tilting moves the y axis
    assert full[1, 0, 1] == pytest.approx(5.0, abs=1e-9)
    assert full[0, 0, 1] == pytest.approx(0.0, abs=1e-12)


def test_rotation_error_removes_scale_by_cube_root_determinant():
    gt = _rt(_rot_y(5), T0, 0.37)[None]
    pred = _rt(_rot_y(25), T0, 0.21)[None]
    errors = nm.pose_errors(pred, gt, np.array([False]))
    assert errors[0, 0, 0] == pytest.approx(20.0, abs=1e-6)


# ---------------------------------------------------------------------------- matching / AP


def test_match_by_iou_greedy_score_order_and_strict_threshold():
    # Predictions already in score order. pred 0 takes gt 1 (its best); pred 1's best is then
    # gt 0 at 0.6: a match at 0.5, not at 0.6 (strictly above is required).
    overlaps = np.array([[0.5, 0.7], [0.6, 0.65]])
    gt_m, pred_m = nm.match_by_iou(overlaps, np.array([3, 3]), np.array([3, 3]), [0.5, 0.6])
    assert pred_m.tolist() == [[1, 0], [1, -1]]
    assert gt_m.tolist() == [[1, 0], [-1, 0]]
    # A prediction of another class never matches.
    _, pred_m = nm.match_by_iou(overlaps, np.array([3, 1]), np.array([3, 3]), [0.5])
    assert pred_m.tolist() == [[1, -1]]


def test_match_by_pose_takes_first_within_thresholds_by_degree_plus_cm():
    # gt 0: 4 deg + 3 cm (sum 7); gt 1: 1 deg + 4 cm (sum 5) -> gt 1 is tried first.
    errors = np.array([[[4.0, 3.0], [1.0, 4.0]]])
    gt_m, pred_m = nm.match_by_pose(errors, [1], [1, 1], [5.0, 2.0], [5.0, 3.0])
    # (5 deg, 5 cm): gt 1; (5 deg, 3 cm): gt 1 fails cm, gt 0 fits; (2 deg, 5 cm): gt 1;
    # (2 deg, 3 cm): none.
    assert pred_m[:, :, 0].tolist() == [[1, 0], [1, -1]]
    assert gt_m[0, 0].tolist() == [-1, 0]


def test_average_precision_by_hand():
    # Ranked: TP, FP, TP, FP with 3 ground truths: precision 1, 1/2, 2/3, 1/2 at recall
    # 1/3, 1/3, 2/3, 2/3 -> AP = 1/3 * 1 + 1/3 * 2/3.
    matches = np.array([0, -1, 1, -1])
    scores = np.array([0.9, 0.8, 0.7, 0.6])
    expected = 1 / 3 * 1 + 1 / 3 * 2 / 3
    assert nm.average_precision(matches, scores, 3) == pytest.approx(expected, abs=1e-12)
    # The ranking comes from the scores, not the order given.
    perm = np.array([2, 0, 3, 1])
    assert nm.average_precision(matches[perm], scores[perm], 3) == pytest.approx(expected)
    # Batched over thresholds.
    batched = nm.average_precision(np.stack([matches, -np.ones(4, int)]), scores, 3)
    assert batched.tolist() == pytest.approx([expected, 0.0])
    assert nm.average_precision(np.zeros(0, int), np.zeros(0), 0) == 0.0


# ---------------------------------------------------------------------------- whole protocol


def _entry(gt, preds, handle=None):
    """gt: list of (class_id, RT, scale); preds: list of (class_id, RT, scale, score)."""
    return nm.make_result_entry(
        gt_class_ids=[g[0] for g in gt],
        gt_RTs=np.array([g[1] for g in gt]).reshape(-1, 4, 4),
        gt_scales=np.array([g[2] for g in gt]).reshape(-1, 3),
        gt_handle_visibility=handle,
        pred_class_ids=[p[0] for p in preds],
        pred_RTs=np.array([p[1] for p in preds]).reshape(-1, 4, 4),
        pred_scales=np.array([p[2] for p in preds]).reshape(-1, 3),
        pred_scores=[p[3] for p in preds],
    )


CAMERA = category_by_name("camera").id
MUG = category_by_name("mug").id


def test_hand_checked_result_set_iou_and_pose_ap():
    far = np.array([0.3, 0.0, 4.0])
    a, b, c = T0, T0 + [0.1, 0, 0.2], T0 + [-0.1, 0, 0.1]
    results = [
        # image 0: gt A. Preds: A exact (0.9), A duplicate (0.8: A is taken -> FP).
        _entry(
            [(CAMERA, _rt(np.eye(3), a), SIZE)],
            [(CAMERA, _rt(np.eye(3), a), SIZE, 0.9), (CAMERA, _rt(np.eye(3), a), SIZE, 0.8)],
        ),
        # image 1: gt C. Preds: C rotated 7 deg about x (0.7), one far away (0.6: FP).
        _entry(
            [(CAMERA, _rt(np.eye(3), c), SIZE)],
            [(CAMERA, _rt(_rot_x(7), c), SIZE, 0.7), (CAMERA, _rt(np.eye(3), far), SIZE, 0.6)],
        ),
        # image 2: gt B, never predicted.
        _entry([(CAMERA, _rt(np.eye(3), b), SIZE)], []),
    ]
    # Preconditions, with the corner-loop IoU: the far prediction overlaps C by < 0.1.
    assert _loop_quirk_iou(_rt(np.eye(3), far), SIZE, _rt(np.eye(3), c), SIZE) < 0.1
    iou_rot = _loop_quirk_iou(_rt(_rot_x(7), c), SIZE, _rt(np.eye(3), c), SIZE)
    assert 0.25 < iou_rot < 0.99
    ev = nm.compute_nocs_aps(results)
    row = category_by_name("camera").index
    # IoU 0.25 (C matched): TP FP TP FP with 3 gts -> 1/3 + 1/3 * 2/3.
    assert ev.iou_ap(row, 0.25) == pytest.approx(1 / 3 + 2 / 9, abs=1e-9)
    # IoU above the rotated pair's IoU: only A matched: TP FP FP FP -> 1/3.
    above = math.ceil(iou_rot * 100 + 1e-9) / 100
    assert ev.iou_ap(row, above) == pytest.approx(1 / 3, abs=1e-9)
    # Pose AP: only the IoU-0.1 matches enter (preds 0.9 and 0.7, gts A and C; B and the FPs
    # leave). At 5 deg: TP, FP -> recall 1/2 at precision 1 -> 1/2. At 10 deg: both.
    assert ev.pose_ap(row, 5.0, 2.0) == pytest.approx(0.5, abs=1e-9)
    assert ev.pose_ap(row, 10.0, 2.0) == pytest.approx(1.0, abs=1e-9)
    assert ev.num_gt[row] == 3
    # Only the camera has ground truth: the mean is the camera's AP, the others are nan.
    assert ev.iou_ap(-1, 0.25) == pytest.approx(ev.iou_ap(row, 0.25))
    assert np.isnan(ev.iou_aps[category_by_name("bottle").index]).all()
    # Without use_matches_for_pose, B stays in the denominator and the FPs enter.
    ev_all = nm.compute_nocs_aps(results, use_matches_for_pose=False)
    # 10 deg 2 cm: ranked 0.9 TP(A), 0.8 FP, 0.7 TP(C), 0.6 FP over 3 gts.
    assert ev_all.pose_ap(row, 10.0, 2.0) == pytest.approx(1 / 3 + 2 / 9, abs=1e-9)


@pytest.mark.parametrize(
    ("handle", "symmetric"), [([0], True), ([1], False), (None, False)]
)
def test_mug_symmetry_follows_handle_visibility(handle, symmetric):
    gt = [(MUG, _rt(np.eye(3), T0), SIZE)]
    pred = [(MUG, _rt(_rot_y(36), T0), SIZE, 0.9)]
    ev = nm.compute_nocs_aps([_entry(gt, pred, handle)])
    row = category_by_name("mug").index
    if symmetric:
        assert ev.pose_ap(row, 5.0, 2.0) == pytest.approx(1.0)
        assert ev.iou_ap(row, 0.75) == pytest.approx(1.0)
    else:  # 36 deg off, handle visible (or unknown = visible)
        assert ev.pose_ap(row, 10.0, 10.0) == 0.0
        assert ev.pose_ap(row, 40.0, 10.0) == pytest.approx(1.0)
        q = _loop_quirk_iou(pred[0][1], SIZE, gt[0][1], SIZE)  # no spin search
        assert q < 0.98
        assert ev.iou_ap(row, math.floor(q * 100) / 100 - 0.01) == pytest.approx(1.0)
        assert ev.iou_ap(row, math.ceil(q * 100) / 100 + 0.01) == 0.0


def test_bottle_spun_about_y_scores_perfectly():
    bottle = category_by_name("bottle")
    gt = [(bottle.id, _rt(np.eye(3), T0), SIZE)]
    pred = [(bottle.id, _rt(_rot_y(36), T0), SIZE, 0.5)]
    summary = nm.evaluate_results([_entry(gt, pred)])
    assert summary["bottle"]["5deg2cm"] == pytest.approx(100.0)
    assert summary["bottle"]["iou75"] == pytest.approx(100.0)
    assert summary["mean"]["iou75"] == pytest.approx(100.0)


def test_mean_over_six_categories_and_summary_keys():
    from gpv_pose_core.categories import CATEGORIES

    gts, preds = [], []
    for k, cat in enumerate(CATEGORIES):
        t = T0 + [0.4 * k, 0, 0]
        gts.append((cat.id, _rt(np.eye(3), t), SIZE))
        # All perfect except the laptop, which is never predicted.
        if cat.name != "laptop":
            preds.append((cat.id, _rt(np.eye(3), t), SIZE, 0.5))
    summary = nm.evaluate_results([_entry(gts, preds)])
    assert set(summary) == {c.name for c in CATEGORIES} | {"mean"}
    for values in summary.values():
        assert set(values) == {
            "iou25", "iou50", "iou75", "5deg2cm", "5deg5cm", "10deg2cm", "10deg5cm", "10deg10cm"
        }
    assert summary["laptop"]["iou25"] == 0.0
    assert summary["laptop"]["10deg10cm"] == 0.0
    assert summary["camera"]["10deg10cm"] == pytest.approx(100.0)
    assert summary["mean"]["iou50"] == pytest.approx(500.0 / 6.0)
    assert summary["mean"]["5deg2cm"] == pytest.approx(500.0 / 6.0)


def test_both_scale_conventions_score_the_same():
    rng = np.random.default_rng(11)
    metric, normalised = [], []
    for _ in range(4):
        cid = int(rng.integers(1, 7))
        size = rng.uniform(0.05, 0.3, 3)
        s = float(np.linalg.norm(size))
        r_gt = _rot_y(rng.uniform(0, 360))
        r_pred = _rot_x(rng.uniform(-8, 8)) @ r_gt
        t_gt = T0 + rng.normal(0, 0.2, 3)
        t_pred = t_gt + rng.normal(0, 0.01, 3)
        size_pred = size * rng.uniform(0.9, 1.1, 3)
        s_pred = float(np.linalg.norm(size_pred))
        score = float(rng.random())
        metric.append(_entry([(cid, _rt(r_gt, t_gt), size)],
                             [(cid, _rt(r_pred, t_pred), size_pred, score)]))
        normalised.append(_entry([(cid, _rt(r_gt, t_gt, s), size / s)],
                                 [(cid, _rt(r_pred, t_pred, s_pred), size_pred / s_pred, score)]))
    a = nm.compute_nocs_aps(metric)
    b = nm.compute_nocs_aps(normalised)
    np.testing.assert_allclose(a.iou_aps, b.iou_aps, atol=1e-12)
    np.testing.assert_allclose(a.pose_aps, b.pose_aps, atol=1e-12)


def test_corrected_iou_option_changes_only_iou():
    gt = [(CAMERA, _rt(np.eye(3), T0), SIZE)]
    pred = [(CAMERA, _rt(np.eye(3), T0 + [SIZE[0] / 2, 0, 0]), SIZE, 0.5)]
    entry = [_entry(gt, pred)]
    corrected = nm.compute_nocs_aps(entry, corrected_iou=True)
    row = category_by_name("camera").index
    # Corrected IoU is exactly 1/3: matched at 0.33, not at 0.34.
    assert corrected.iou_ap(row, 0.33) == 1.0
    assert corrected.iou_ap(row, 0.34) == 0.0
    quirk = nm.compute_nocs_aps(entry)
    q = _loop_quirk_iou(pred[0][1], SIZE, gt[0][1], SIZE)
    assert quirk.iou_ap(row, math.floor(q * 100 - 1e-6) / 100) == 1.0
    np.testing.assert_array_equal(quirk.pose_aps, corrected.pose_aps)


def test_bad_entries_raise_result_format_error():
    good = _entry([(CAMERA, _rt(np.eye(3), T0), SIZE)], [])
    bad = dict(good, gt_RTs=np.zeros((1, 3, 4)))
    with pytest.raises(nm.ResultFormatError, match="gt_RTs"):
        nm.compute_nocs_aps([bad])
    missing = {k: v for k, v in good.items() if k != "pred_scores"}
    with pytest.raises(nm.ResultFormatError, match="pred_scores"):
        nm.normalize_result_entry(missing)
    bad_row = dict(good, gt_RTs=np.ones((1, 4, 4)))
    with pytest.raises(nm.ResultFormatError, match="last row"):
        nm.normalize_result_entry(bad_row)


def test_missing_handle_visibility_counts_as_visible():
    entry = _entry([(MUG, _rt(np.eye(3), T0), SIZE)], [])
    del entry["gt_handle_visibility"]
    assert nm.normalize_result_entry(entry)["gt_handle_visibility"].tolist() == [1]


# ------------------------------------------------------------------- mugs by handle visibility


def _handle_results():
    """Two images with mugs: C (visible, exact), D (visible, 36 deg about y off), A (hidden,
    36 deg about y off: right under symmetry), B (hidden, its prediction turned 90 deg about
    x: wrong even for a symmetric mug), plus an
    image whose only mug is a false positive next to a camera."""
    a, b, c, d = T0, T0 + [0.3, 0, 0], T0 + [-0.3, 0, 0.1], T0 + [0, 0.3, 0.2]
    spun = _rot_y(36)
    return [
        _entry(
            [(MUG, _rt(np.eye(3), c), SIZE), (MUG, _rt(np.eye(3), a), SIZE), (CAMERA,
              _rt(np.eye(3), d), SIZE)],
            [(MUG, _rt(spun, a), SIZE, 0.9), (MUG, _rt(np.eye(3), c), SIZE, 0.7),
             (CAMERA, _rt(np.eye(3), d), SIZE, 0.5)],
            [1, 0, 1],
        ),
        _entry(
            [(MUG, _rt(np.eye(3), b), SIZE), (MUG, _rt(np.eye(3), d), SIZE)],
            [(MUG, _rt(_rot_x(90), b), SIZE, 0.8),
             (MUG, _rt(spun, d), SIZE, 0.6)],
            [0, 1],
        ),
        _entry([(CAMERA, _rt(np.eye(3), a), SIZE)], [(MUG, _rt(np.eye(3), b), SIZE, 0.05)]),
    ]


def test_split_mugs_by_handle_assigns_predictions_to_their_ground_truth():
    visible, hidden = nm.split_mugs_by_handle(_handle_results())
    assert [len(e["gt_class_ids"]) for e in visible] == [1, 1, 0]
    assert [len(e["gt_class_ids"]) for e in hidden] == [1, 1, 0]
    # Scores tell the predictions apart: A's (0.9) and the far one next to B (0.8) are hidden.
    def scores(entries):
        return [[round(float(x), 4) for x in e["pred_scores"]] for e in entries]

    assert scores(hidden) == [[0.9], [0.8], [0.05]]
    assert scores(visible) == [[0.7], [0.6], [0.05]]
    assert all((e["gt_handle_visibility"] == 0).all() for e in hidden)
    assert all(set(e["gt_class_ids"].tolist()) <= {MUG} for e in visible + hidden)


def test_mug_handle_summary_by_hand():
    rows = nm.mug_handle_summary(_handle_results())
    assert list(rows) == list(nm.MUG_HANDLE_ROWS)
    vis, hid = rows["mug (handle visible)"], rows["mug (handle hidden)"]
    assert vis["num_gt"] == 2 and hid["num_gt"] == 2
    # Hidden: A right (symmetric about y, 0.9), B wrong (0.8: turned about x); the 0.05 false
    # positive ranks last. Recall 1/2 at precision 1: AP 50 %.
    assert hid["iou75"] == pytest.approx(50.0)
    assert hid["5deg2cm"] == pytest.approx(50.0)
    assert hid["10deg10cm"] == pytest.approx(50.0)
    # Visible: C exact (0.7), D 36 deg off (0.6, no spin search for a visible handle).
    assert vis["5deg2cm"] == pytest.approx(50.0)
    assert vis["10deg10cm"] == pytest.approx(50.0)
    assert vis["iou25"] == pytest.approx(100.0)
    # The full evaluation's mug row mixes both groups: 0.9 A right, 0.8 B wrong, 0.7 C right,
    # 0.6 D wrong at 5 degrees, over 4 mugs: 1/4 * 1 + 1/4 * 2/3.
    full = nm.evaluate_results(_handle_results())["mug"]
    assert full["5deg2cm"] == pytest.approx(100.0 * (0.25 + 0.25 * 2.0 / 3.0))


def test_mug_handle_summary_without_hidden_mugs_has_an_empty_hidden_row():
    entry = _entry([(MUG, _rt(np.eye(3), T0), SIZE)], [(MUG, _rt(np.eye(3), T0), SIZE, 0.5)])
    rows = nm.mug_handle_summary([entry])
    assert rows["mug (handle visible)"]["10deg5cm"] == pytest.approx(100.0)
    assert rows["mug (handle hidden)"]["num_gt"] == 0
    assert math.isnan(rows["mug (handle hidden)"]["10deg5cm"])
