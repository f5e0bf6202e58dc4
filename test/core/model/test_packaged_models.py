"""The packaged model files themselves: what the repository promises about them.

Each packaged model is committed once per release, fp16, at most 20 MB (every version stays in
git history); its metadata names the model, the point count it runs at and, for a model whose
pose heads were pruned (release 8 on), the pruning record that matches the tensors. Skipped
where this checkout lacks a file.
"""

from __future__ import annotations

import pytest

from gpv_pose_core.model.checkpoints import (
    PACKAGED_MODELS,
    load_network,
    packaged_model_path,
    read_metadata,
)
from gpv_pose_core.model.network import HEAD_WIDTH

POINTS = {"default": 1028, "fast": 256}  # the design's count, and the fast model's
MAX_BYTES = 20 * 2**20


@pytest.mark.parametrize("name", sorted(PACKAGED_MODELS))
def test_packaged_model_file_is_small_half_precision_and_says_what_it_is(name: str) -> None:
    path = packaged_model_path(name)
    if not path.is_file():
        pytest.skip(f"no packaged model {name!r} in this checkout")
    assert path.stat().st_size <= MAX_BYTES, f"{path.name}: {path.stat().st_size} bytes"
    meta = read_metadata(path)
    assert meta["dtype"] == "float16"
    assert meta["model"] == name
    assert int(meta["num_points_train"]) == POINTS[name]
    assert isinstance(meta.get("release"), int)

    net = load_network(path)
    record = meta.get("pruning")
    if record is None:
        assert net.head_width == HEAD_WIDTH
    else:
        assert net.head_width == record["head_width"] < record["from_head_width"] == HEAD_WIDTH
        assert record["calibration_points"] == POINTS[name]
        assert set(record["relative_error"]) == {"rot_green", "rot_red", "ts"}
        assert max(record["relative_error"].values()) < 0.01  # the refitted layers' own error
