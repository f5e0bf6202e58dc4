"""NOCS result pickles: round trip, accepted layouts, and the restricted unpickler."""

from __future__ import annotations

import os
import pickle

import numpy as np
import pytest

from gpv_pose_core.evaluation.nocs_metrics import (
    ResultFormatError,
    evaluate_results,
    make_result_entry,
)
from gpv_pose_core.evaluation.result_io import (
    UnsafePickleError,
    load_results,
    read_pickle,
    save_results,
)


def _entry(seed: int, n_gt: int = 2, n_pred: int = 3) -> dict:
    rng = np.random.default_rng(seed)

    def rts(n):
        out = np.tile(np.eye(4), (n, 1, 1))
        out[:, :3, 3] = rng.normal(0, 0.2, (n, 3)) + [0, 0, 1]
        return out

    return make_result_entry(
        gt_class_ids=rng.integers(1, 7, n_gt),
        gt_RTs=rts(n_gt),
        gt_scales=rng.uniform(0.05, 0.3, (n_gt, 3)),
        gt_handle_visibility=rng.integers(0, 2, n_gt),
        pred_class_ids=rng.integers(1, 7, n_pred),
        pred_RTs=rts(n_pred),
        pred_scales=rng.uniform(0.05, 0.3, (n_pred, 3)),
        pred_scores=rng.random(n_pred),
        image_path=f"test/scene_{seed:04d}/0000",
    )


def _assert_same(a: dict, b: dict) -> None:
    assert set(a) <= set(b)
    for key, value in a.items():
        if isinstance(value, np.ndarray):
            np.testing.assert_array_equal(np.asarray(b[key]), value)
            assert np.asarray(b[key]).shape == value.shape
        else:
            assert b[key] == value


def test_round_trip_of_a_result_pickle(tmp_path):
    results = [_entry(k) for k in range(3)] + [_entry(9, n_gt=0, n_pred=0)]
    path = save_results(tmp_path / "sub" / "results.pkl", results)
    assert path.is_file()
    loaded = load_results(path)
    assert len(loaded) == len(results)
    for original, back in zip(results, loaded, strict=True):
        _assert_same(original, back)
    np.testing.assert_equal(evaluate_results(loaded), evaluate_results(results))  # nan == nan
    # Only the final file is left behind (the write is atomic through a temporary file).
    assert [p.name for p in path.parent.iterdir()] == ["results.pkl"]


def test_directory_of_per_image_pickles_and_single_dict(tmp_path):
    results = [_entry(k) for k in range(3)]
    folder = tmp_path / "per_image"
    folder.mkdir()
    for k, entry in enumerate(results):
        # Written as NOCS / SPD do: one dict per file, plain pickle.
        with open(folder / f"results_test_scene_1_{k:04d}.pkl", "wb") as handle:
            pickle.dump(entry, handle, protocol=2)
    (folder / "readme.txt").write_text("not a pickle")
    loaded = load_results(folder)
    assert len(loaded) == 3
    for original, back in zip(results, loaded, strict=True):
        _assert_same(original, back)
    single = tmp_path / "one.pkl"
    single.write_bytes(pickle.dumps(results[1]))
    assert len(load_results(single)) == 1
    _assert_same(results[1], load_results(single)[0])


def test_lists_and_missing_handle_visibility_are_accepted(tmp_path):
    entry = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in _entry(4).items()}
    del entry["gt_handle_visibility"]
    path = tmp_path / "lists.pkl"
    path.write_bytes(pickle.dumps([entry]))
    loaded = load_results(path)[0]
    assert loaded["gt_handle_visibility"].tolist() == [1, 1]
    assert loaded["gt_RTs"].shape == (2, 4, 4)


class _Exploit:
    def __init__(self, target: str) -> None:
        self.target = target

    def __reduce__(self):
        return (os.system, (f"touch {self.target}",))


def test_restricted_unpickler_refuses_a_malicious_pickle(tmp_path):
    sentinel = tmp_path / "pwned"
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps([{"gt_class_ids": _Exploit(str(sentinel))}]))
    with pytest.raises(UnsafePickleError, match="system"):
        load_results(path)
    assert not sentinel.exists()
    # Other callables too (builtins.eval), also inside a directory of results.
    folder = tmp_path / "dir"
    folder.mkdir()
    (folder / "a.pkl").write_bytes(
        b"cbuiltins\neval\n(S'__import__(\"os\").getcwd()'\ntR."
    )
    with pytest.raises(UnsafePickleError, match="builtins.eval"):
        load_results(folder)


def test_bad_files_raise_result_format_error(tmp_path):
    with pytest.raises(ResultFormatError, match="does not exist"):
        load_results(tmp_path / "missing.pkl")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ResultFormatError, match="no \\*.pkl"):
        load_results(empty)
    garbage = tmp_path / "garbage.pkl"
    garbage.write_bytes(b"not a pickle at all")
    with pytest.raises(ResultFormatError, match="not a valid result pickle"):
        read_pickle(garbage)
    wrong = tmp_path / "wrong.pkl"
    wrong.write_bytes(pickle.dumps(42))
    with pytest.raises(ResultFormatError, match="holds a int"):
        load_results(wrong)
    incomplete = tmp_path / "incomplete.pkl"
    incomplete.write_bytes(pickle.dumps([{"gt_class_ids": [1]}]))
    with pytest.raises(ResultFormatError, match="entry 0.*pred_RTs"):
        load_results(incomplete)
    with pytest.raises(ResultFormatError, match="entry 0"):
        save_results(tmp_path / "x.pkl", [{"gt_class_ids": [1]}])


def test_numpy1_module_names_are_accepted(tmp_path):
    # Files written by numpy 1.x (NOCS, SPD) name numpy.core.multiarray, not numpy._core.
    entry = _entry(7)
    data = pickle.dumps([entry], protocol=2)
    assert b"numpy._core.multiarray" in data
    old = data.replace(b"numpy._core.multiarray", b"numpy.core.multiarray")
    path = tmp_path / "old.pkl"
    path.write_bytes(old)
    _assert_same(entry, load_results(path)[0])


def test_saved_results_have_the_permissions_of_a_plain_open(tmp_path):
    old = os.umask(0o022)
    try:
        path = save_results(tmp_path / "r.pkl", [_entry(0)])
        assert path.stat().st_mode & 0o777 == 0o644
    finally:
        os.umask(old)
