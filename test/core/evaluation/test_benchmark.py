"""``gpv-pose bench`` end to end with one iteration: JSON fields and consistency of the figures."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from gpv_pose_core.evaluation import benchmark as bench
from gpv_pose_core.model import hardware
from gpv_pose_core.model.ops import gcn3d_kernels

pytest.importorskip("gpv_pose_core.estimator")
pytest.importorskip("gpv_pose_core.data.synth")


def _parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    return parser.parse_args(argv)


def test_bench_one_iteration_writes_consistent_json(tmp_path: Path, capsys) -> None:
    out = tmp_path / "bench.json"
    args = _parse(
        [
            "--objects",
            "1",
            "--iterations",
            "1",
            "--warmup",
            "0",
            "--reference-iterations",
            "1",
            "--precision",
            "fp32",
            "--checkpoint",
            str(tmp_path / "none.safetensors"),
            "--json",
            str(out),
        ]
    )
    # A checkpoint that does not exist is a clear error, not a crash.
    assert bench.run(args) == 1
    assert "cannot load checkpoint" in capsys.readouterr().err

    args.checkpoint = None
    assert bench.run(args) == 0
    printed = capsys.readouterr().out
    data = json.loads(out.read_text())
    assert data["cpu"] == hardware.cpu_description()
    assert data["weights"] in printed
    assert data["bf16_supported"] == hardware.cpu_supports_amx_bf16()
    status = gcn3d_kernels.native_kernels_status()
    assert data["native_kernels"].startswith(status)
    level = gcn3d_kernels.native_kernels_info().get("level")
    if status == "ready":
        assert f"level {level}" in data["native_kernels"]
        assert f"native kernels {level}" in data["isa"] and "ATen" in data["isa"]
    assert data["load_average_start"] is None or data["load_average_start"] >= 0
    (scene,) = data["scenes"]
    assert scene["objects_requested"] == 1 and scene["objects"] == 1
    names = [v["variant"] for v in scene["variants"]]
    assert names == ["full_forward", "fast_fp32"]
    for v in scene["variants"]:
        assert v["iterations"] == 1
        assert v["isa"] == (level or "torch") and v["precision"] == "fp32"
        assert f"[{v['isa']}/fp32]" in printed
        assert v["ms_median"] > 0 and v["ms_p95"] >= v["ms_min"] > 0
        assert v["objects_per_s"] == pytest.approx(scene["objects"] / (v["ms_median"] / 1e3))
        assert v["network_ms_median"] <= v["ms_median"]
    full, fast = scene["variants"]
    assert full["max_rotation_diff_deg"] is None
    # Same seed, same points, same pooling draws: fp32 fast path == full forward to rounding.
    assert fast["max_rotation_diff_deg"] < 1e-2
    assert fast["max_translation_diff_mm"] < 1e-2
    assert fast["max_size_diff_mm"] < 1e-2
    # The verdict follows from the figures and the fp32 tolerance.
    assert fast["tolerance_deg_mm"] == list(bench.FP32_TOLERANCE)
    assert fast["within_tolerance"] is True
    assert full["within_tolerance"] is None
    assert data["torch_threads"] >= 1 and data["torch_interop_threads"] >= 1
    assert data["omp_wait_policy"] in printed
    assert data["box_refinement"] is True and "box refinement: on" in printed


def test_bench_rejects_bad_options() -> None:
    with pytest.raises(bench.BenchError):
        bench.run_bench(objects=[0], iterations=1)
    with pytest.raises(bench.BenchError):
        bench.run_bench(objects=[1], iterations=0)
    with pytest.raises(bench.BenchError):
        bench.run_bench(objects=[1], precision="fp8")
    with pytest.raises(bench.BenchError, match="samples"):
        bench.run_bench(objects=[1], samples=0)


def test_hardware_flags_follow_proc_cpuinfo() -> None:
    text = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").exists() else ""
    flag_lines = [ln for ln in text.splitlines() if ln.split(":")[0].strip() == "flags"]
    flags = set(flag_lines[0].split(":", 1)[1].split()) if flag_lines else set()
    assert hardware.cpu_flags() == frozenset(flags)
    assert hardware.cpu_supports_avx512() == ("avx512f" in flags)
    if not {"amx_bf16", "amx_tile"} <= flags:
        assert not hardware.cpu_supports_amx_bf16()
    desc = hardware.cpu_description()
    assert hardware.cpu_model_name() in desc
    assert ("AMX-BF16" in desc) == hardware.cpu_supports_amx_bf16()


def test_bench_runs_a_checkpoint_at_its_training_point_count(tmp_path: Path) -> None:
    from gpv_pose_core.model.checkpoints import save_checkpoint
    from gpv_pose_core.model.network import GPVNet

    ckpt = save_checkpoint(tmp_path / "m.safetensors", GPVNet(), {"num_points_train": 256})
    report = bench.run_bench([1], iterations=1, warmup=0, precision="fp32", checkpoint=ckpt,
                             include_reference=False)
    assert report.num_points == 256
    report = bench.run_bench([1], iterations=1, warmup=0, precision="fp32", checkpoint=ckpt,
                             include_reference=False, num_points=512)
    assert report.num_points == 512
    # samples: every object's draws averaged, objects/s counting objects; the report says so
    report = bench.run_bench([2], iterations=1, warmup=0, precision="fp32", checkpoint=ckpt,
                             samples=3)
    assert report.samples == 3 and "x 3 draws averaged" in bench.format_report(report)
    full, fast = report.scenes[0].variants
    # the reference averages the same draws: translations and sizes (plain means) agree; the
    # random weights' rotations scatter between draws, so their mean is ill-conditioned and
    # its rounding differences are not checked here
    assert fast.max_translation_diff_mm < 0.01 and fast.max_size_diff_mm < 0.01
    assert fast.objects_per_s == pytest.approx(report.scenes[0].objects / (fast.ms_median / 1e3))


class _Recorder:
    """A stand-in estimator that records which estimator ran each frame."""

    REFINEMENT_ATTRIBUTES = ()

    def __init__(self, name: str, calls: list[str]) -> None:
        self.name, self.calls = name, calls

    def estimate_frame(self, depth, instances, K):
        from gpv_pose_core.estimator import FrameResult

        self.calls.append(self.name)
        return FrameResult(poses=[], skipped=[], timings_ms={"network": 0.0})


def test_cost_of_times_the_estimator_without_the_steps_frame_by_frame_in_turn() -> None:
    calls: list[str] = []
    scene = argparse.Namespace(depth_mm=None, instances=None, K=None)
    wall, _, _, without = bench._time_variant(_Recorder("with", calls), scene, 4, 1,
                                              _Recorder("without", calls))
    assert len(wall) == len(without) == 4
    # warm-up, then pairs whose first frame alternates
    assert calls == ["with", "without", "with", "without", "without", "with", "with",
                     "without", "without", "with"]


def test_cost_of_reports_the_median_of_the_paired_differences(monkeypatch, capsys) -> None:
    seen: list[object] = []

    def fake(estimator, scene, iterations, warmup, without=None):
        seen.append(without)
        return [10.0, 12.0, 20.0], [{"network": 1.0}] * 3, [], [7.0, 10.0, 15.0]

    monkeypatch.setattr(bench, "_time_variant", fake)
    args = _parse(["--objects", "1", "--iterations", "3", "--precision", "fp32",
                   "--no-reference", "--cost-of", "heading", "up", "handle-network", "up"])
    assert args.cost_of == ["heading", "up", "handle-network", "up"]
    assert bench.run(args) == 0
    printed = capsys.readouterr().out
    # differences 3, 2, 5: median 3; without: median 10
    assert "heading+up+handle-network: 3.0 ms a frame (10.0 ms median without" in printed
    [without] = seen
    assert without.heading_refinement is None and without.up_refinement is None
    assert without.handle_refinement.use_network is False
    assert without.box_refinement is not None and without.face_refinement is not None
    report = bench.run_bench([1], iterations=3, precision="fp32", include_reference=False,
                             cost_of=("faces",))
    [variant] = report.scenes[0].variants
    assert variant.cost_of == ("faces",) and variant.cost_ms_median == 3.0
    assert seen[-1].face_refinement is None and seen[-1].heading_refinement is not None


def test_cost_of_refuses_unknown_or_switched_off_steps() -> None:
    with pytest.raises(bench.BenchError, match="--cost-of takes"):
        bench.run_bench([1], iterations=1, cost_of=("lens",))
    with pytest.raises(bench.BenchError, match="that step is off"):
        bench.run_bench([1], iterations=1, cost_of=("up",), refine_up=False)
    with pytest.raises(bench.BenchError, match="that step is off"):
        bench.run_bench([1], iterations=1, cost_of=("handle-network",), refine_handle=False)
    with pytest.raises(SystemExit):
        _parse(["--cost-of", "lens"])
