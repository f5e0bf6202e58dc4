"""Checkpoint round trips (safetensors fp32/fp16, the authors' .pth layouts) and bad files."""

from __future__ import annotations

import json
import os
import struct
from pathlib import Path

import numpy as np
import pytest
import torch

from gpv_pose_core.categories import CATEGORIES, mean_sizes_m
from gpv_pose_core.model.checkpoints import (
    FORMAT_VERSION,
    PACKAGED_MODELS,
    CheckpointError,
    default_checkpoint_path,
    load_network,
    load_state_dict,
    packaged_model_path,
    packaged_name,
    read_metadata,
    resolve_checkpoint,
    save_checkpoint,
)
from gpv_pose_core.model.network import GPVNet


@pytest.fixture(scope="module")
def net() -> GPVNet:
    torch.manual_seed(0)
    network = GPVNet()
    # Non-default BN statistics so a round trip that dropped buffers would show.
    with torch.no_grad():
        for name, buf in network.named_buffers():
            if name.endswith("running_mean"):
                buf.uniform_(-0.1, 0.1)
            elif name.endswith("running_var"):
                buf.uniform_(0.5, 1.5)
    return network.eval()


@pytest.fixture(scope="module")
def reference(net: GPVNet) -> dict[str, torch.Tensor]:
    return net.state_dict()


def _assert_same_state(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert a.keys() == b.keys()
    for key in a:
        assert a[key].dtype == b[key].dtype, key
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0, msg=key)


def test_fp32_round_trip_and_metadata(tmp_path: Path, net: GPVNet, reference) -> None:
    path = save_checkpoint(
        tmp_path / "sub" / "model.safetensors",
        net,
        metadata={"trained_on": "synthetic 100 scenes", "extra": {"epochs": 3, "lr": 1e-4}},
    )
    loaded = load_network(path)
    assert isinstance(loaded, GPVNet) and not loaded.training
    _assert_same_state(loaded.state_dict(), reference)
    meta = read_metadata(path)
    assert meta["format_version"] == FORMAT_VERSION
    assert meta["trained_on"] == "synthetic 100 scenes"
    assert meta["extra"] == {"epochs": 3, "lr": 1e-4}
    assert meta["dtype"] == "float32"
    assert meta["categories"] == [{"id": c.id, "name": c.name} for c in CATEGORIES]
    np.testing.assert_allclose(meta["mean_sizes_m"], mean_sizes_m(), atol=1e-6)
    # Same weights -> same outputs (seeded, so the random pooling draws agree).
    points = torch.randn(1, 128, 3, generator=torch.Generator().manual_seed(1)) * 0.05
    points[..., 2] += 0.8
    index = torch.tensor([2])
    with torch.inference_mode():
        torch.manual_seed(5)
        a = net.forward_pose(points, index)
        torch.manual_seed(5)
        b = loaded.forward_pose(points, index)
    for x, y in zip(a, b, strict=True):
        torch.testing.assert_close(x, y, rtol=0, atol=0)


def test_fp16_round_trip(tmp_path: Path, net: GPVNet, reference) -> None:
    full = save_checkpoint(tmp_path / "full.safetensors", net)
    half = save_checkpoint(tmp_path / "half.safetensors", net, half=True)
    assert half.stat().st_size < 0.55 * full.stat().st_size
    state = load_state_dict(half, reference)
    assert read_metadata(half)["dtype"] == "float16"
    for key, value in reference.items():
        assert state[key].dtype == value.dtype, key
        if value.is_floating_point():
            torch.testing.assert_close(state[key], value.half().float(), rtol=0, atol=0)
        else:
            assert torch.equal(state[key], value)


@pytest.mark.parametrize("layout", ["plain", "wrapped", "module_prefix", "legacy"])
def test_authors_pth_layouts(tmp_path: Path, reference, layout: str) -> None:
    path = tmp_path / "model.pth"
    if layout == "plain":
        torch.save(reference, path)
    elif layout == "wrapped":
        torch.save({"state_dict": reference, "epoch": 149}, path)
    elif layout == "module_prefix":
        torch.save({f"module.{k}": v for k, v in reference.items()}, path)
    else:
        torch.save(reference, path, _use_new_zipfile_serialization=False)
    _assert_same_state(load_state_dict(path, reference), reference)
    assert read_metadata(path) == {"format": "pytorch-state-dict"}


def test_load_network_from_pth(tmp_path: Path, reference) -> None:
    path = tmp_path / "authors.pth"
    torch.save(reference, path)
    _assert_same_state(load_network(path).state_dict(), reference)


def _error(path: Path, reference, match: str) -> str:
    with pytest.raises(CheckpointError, match=match) as info:
        load_state_dict(path, reference)
    assert str(path) in str(info.value)
    return str(info.value)


def test_missing_empty_and_directory(tmp_path: Path, reference) -> None:
    _error(tmp_path / "nope.safetensors", reference, "does not exist")
    empty = tmp_path / "empty.pth"
    empty.write_bytes(b"")
    _error(empty, reference, "empty")
    _error(tmp_path, reference, "not a regular file")


def test_truncated_files(tmp_path: Path, net: GPVNet, reference) -> None:
    good = save_checkpoint(tmp_path / "good.safetensors", net)
    data = good.read_bytes()
    cut = tmp_path / "cut.safetensors"
    cut.write_bytes(data[: len(data) // 2])
    _error(cut, reference, "truncated")
    header_only = tmp_path / "header_cut.safetensors"
    header_only.write_bytes(data[:200])
    _error(header_only, reference, "truncated")
    pth = tmp_path / "good.pth"
    torch.save(reference, pth)
    cut_pth = tmp_path / "cut.pth"
    cut_pth.write_bytes(pth.read_bytes()[: pth.stat().st_size // 2])
    _error(cut_pth, reference, "corrupt or truncated")


def test_corrupt_and_unknown_files(tmp_path: Path, reference) -> None:
    noise = tmp_path / "noise.bin"
    noise.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    _error(noise, reference, "neither a safetensors file nor a PyTorch")
    text = tmp_path / "model.safetensors"
    text.write_text("hello, this is not a model")
    _error(text, reference, "neither")
    bad_json = tmp_path / "badjson.safetensors"
    body = b"{not json at all}"
    bad_json.write_bytes(struct.pack("<Q", len(body)) + body)
    _error(bad_json, reference, "not valid JSON")


def test_foreign_and_mismatching_keys(tmp_path: Path, reference) -> None:
    foreign = tmp_path / "resnet.pth"
    torch.save({"fc.weight": torch.zeros(10, 512), "fc.bias": torch.zeros(10)}, foreign)
    message = _error(foreign, reference, "not a GPV-Pose model")
    assert "fc.weight" in message
    partial = dict(reference)
    dropped = sorted(partial)[:3]
    for key in dropped:
        del partial[key]
    partial["posenet.extra.weight"] = torch.zeros(3)
    path = tmp_path / "partial.pth"
    torch.save(partial, path)
    message = _error(path, reference, "3 missing keys")
    assert all(key in message for key in dropped)
    assert "posenet.extra.weight" in message


def test_wrong_shapes_are_listed(tmp_path: Path, reference) -> None:
    state = dict(reference)
    keys = ["posenet.ts.conv4.weight", "posenet.rot_green.conv4.bias"]
    state[keys[0]] = torch.zeros(7, 256, 1)
    state[keys[1]] = torch.zeros(5)
    path = tmp_path / "shapes.pth"
    torch.save(state, path)
    message = _error(path, reference, "2 tensors of the wrong shape")
    assert "posenet.ts.conv4.weight is (7, 256, 1), expected (6, 256, 1)" in message
    assert keys[1] in message


def test_non_finite_values(tmp_path: Path, net: GPVNet, reference) -> None:
    state = {k: v.clone() for k, v in reference.items()}
    state["posenet.rot_red.conv2.weight"][0, 0, 0] = float("nan")
    state["posenet.ts.bn1.running_var"][3] = float("inf")
    path = tmp_path / "nan.pth"
    torch.save(state, path)
    message = _error(path, reference, "non-finite")
    assert "posenet.rot_red.conv2.weight" in message and "posenet.ts.bn1.running_var" in message
    # The same through our own format.
    copy = GPVNet()
    copy.load_state_dict(state)
    st = save_checkpoint(tmp_path / "nan.safetensors", copy)
    _error(st, reference, "non-finite")


def test_pth_with_python_objects_is_refused(tmp_path: Path, reference) -> None:
    path = tmp_path / "pickled.pth"
    torch.save({"state_dict": reference, "config": Path("/tmp")}, path)
    _error(path, reference, "weights_only")
    not_tensors = tmp_path / "numbers.pth"
    torch.save({"posenet.a": 1, "posenet.b": [1, 2]}, not_tensors)
    _error(not_tensors, reference, "not tensors")


def test_foreign_safetensors_and_newer_versions(tmp_path: Path, net: GPVNet, reference) -> None:
    from safetensors.torch import save_file

    other = tmp_path / "other.safetensors"
    save_file({k: v.contiguous() for k, v in reference.items()}, str(other), {"format": "pt"})
    _error(other, reference, "not a gpv-pose checkpoint")
    newer = tmp_path / "newer.safetensors"
    meta = {"format": "gpv-pose-checkpoint", "format_version": json.dumps(FORMAT_VERSION + 1)}
    save_file({k: v.contiguous() for k, v in reference.items()}, str(newer), meta)
    _error(newer, reference, "newer than this gpv-pose reads")
    with pytest.raises(CheckpointError, match="reserved"):
        save_checkpoint(tmp_path / "x.safetensors", net, metadata={"format": "mine"})
    with pytest.raises(CheckpointError, match="JSON"):
        save_checkpoint(tmp_path / "y.safetensors", net, metadata={"obj": object()})


def test_default_checkpoint_path_is_packaged_location() -> None:
    path = default_checkpoint_path()
    assert path.name == "gpv_pose_default.safetensors"
    assert path.parent.name == "weights" and path.parent.parent.name == "model"
    assert path.parents[2].name == "gpv_pose_core"


def test_packaged_models_resolve_by_name_and_paths_pass_through(tmp_path: Path,
                                                                monkeypatch) -> None:
    from gpv_pose_core.model import checkpoints

    assert set(PACKAGED_MODELS) == {"default", "fast"}
    assert packaged_model_path("fast").name == "gpv_pose_fast.safetensors"
    assert packaged_model_path() == default_checkpoint_path()
    with pytest.raises(CheckpointError, match="no packaged model is called 'tiny'"):
        packaged_model_path("tiny")
    monkeypatch.setattr(checkpoints, "WEIGHTS_DIR", tmp_path)
    for name in PACKAGED_MODELS:
        with pytest.raises(CheckpointError, match=f"{name!r} is not in this install"):
            resolve_checkpoint(name)
        (tmp_path / PACKAGED_MODELS[name]).write_bytes(b"x")
        assert resolve_checkpoint(name) == tmp_path / PACKAGED_MODELS[name]
    assert resolve_checkpoint(None) == resolve_checkpoint("") == tmp_path / PACKAGED_MODELS[
        "default"]
    assert resolve_checkpoint("runs/m.safetensors") == Path("runs/m.safetensors")
    assert resolve_checkpoint(Path("fast")) == Path("fast")  # a Path is always a file
    assert resolve_checkpoint("./fast") == Path("fast")
    assert [packaged_name(s) for s in (None, "", "default", "fast", Path("fast"), "m.st")] == [
        "default", "default", "default", "fast", None, None]


def test_half_keeps_tensors_beyond_the_fp16_range_in_fp32(tmp_path: Path) -> None:
    torch.manual_seed(3)
    net = GPVNet().eval()
    bn = net.posenet.face_recon.bn1
    with torch.no_grad():
        bn.running_var[:3] = torch.tensor([77332.6, 1.0e6, 65504.0])  # trained models reach this
    path = save_checkpoint(tmp_path / "half.safetensors", net, half=True)
    loaded = load_network(path)
    var = loaded.posenet.face_recon.bn1.running_var
    assert torch.isfinite(var).all()
    assert torch.equal(var, bn.running_var)  # kept in fp32, exactly
    # Everything else is still fp16-rounded (the file stays about half the size).
    w = net.posenet.rot_green.conv1.weight
    torch.testing.assert_close(loaded.posenet.rot_green.conv1.weight, w.half().float())


def test_safetensors_whose_header_length_looks_like_a_pickle(tmp_path: Path, net) -> None:
    # The first byte of a safetensors file is its header length's low byte: 0x80 (a pickle's
    # first byte) when that length is 128 modulo 256. Such a file was once read as a .pth.
    for pad in range(256):
        path = save_checkpoint(tmp_path / "m.safetensors", net, {"pad": "x" * pad})
        if path.read_bytes()[:1] == b"\x80":
            break
    else:
        pytest.fail("no padding gave a header length of 128 modulo 256")
    assert read_metadata(path)["pad"] == "x" * pad
    loaded = load_network(path).state_dict()
    torch.testing.assert_close(loaded["posenet.ts.conv1.weight"],
                               net.state_dict()["posenet.ts.conv1.weight"])


def test_written_files_have_the_permissions_of_a_plain_open(tmp_path):
    """The atomic write goes through ``mkstemp`` (mode 0600); the file a user trains or prunes
    must be readable by other users (a node running as another account) as ``open`` makes it."""
    old = os.umask(0o022)
    try:
        path = save_checkpoint(tmp_path / "m.safetensors", GPVNet(32))
        assert path.stat().st_mode & 0o777 == 0o644
        os.umask(0o077)
        private = save_checkpoint(tmp_path / "p.safetensors", GPVNet(32))
        assert private.stat().st_mode & 0o777 == 0o600
    finally:
        os.umask(old)
