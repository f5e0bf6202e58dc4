"""gpv-pose-node's own command line: --help, --lifecycle, errors for unknown flags."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import fields

import pytest

from gpv_pose_ros.node.params import PARAMETER_DESCRIPTIONS, NodeParams
from gpv_pose_ros.node.usage import NodeArgs, UsageError, parse_node_args, usage_text


@pytest.mark.parametrize(
    ("argv", "want"),
    [
        ([], NodeArgs()),
        (["--help"], NodeArgs(help=True)),
        (["-h"], NodeArgs(help=True)),
        (["--lifecycle"], NodeArgs(lifecycle=True)),
        (["--lifecycle", "--ros-args", "-p", "seed:=1", "-r", "a:=b"], NodeArgs(lifecycle=True)),
        # everything inside --ros-args ... -- belongs to ROS, even flags that look like ours
        (["--ros-args", "--params-file", "x.yaml", "--", "--lifecycle"], NodeArgs(lifecycle=True)),
        (["--ros-args", "-p", "checkpoint:=--help"], NodeArgs()),
    ],
)
def test_parse_node_args(argv, want):
    assert parse_node_args(argv) == want


@pytest.mark.parametrize(
    "argv", [["--bogus"], ["stray"], ["--ros-args", "-p", "a:=1", "--", "-x"]])
def test_unknown_arguments_are_errors(argv):
    with pytest.raises(UsageError):
        parse_node_args(argv)


def test_usage_names_every_parameter_with_default_topics_and_syntax():
    text = usage_text()
    defaults = NodeParams()
    for f in fields(NodeParams):
        assert f"  {f.name} (default " in text, f.name
        assert PARAMETER_DESCRIPTIONS[f.name].split()[0] in text
        if isinstance(getattr(defaults, f.name), bool):
            assert f"{f.name} (default {getattr(defaults, f.name)!r})" in text
    for topic in ("depth/image", "depth/camera_info", "instances", "~/poses", "~/detections",
                  "/tf", "/diagnostics"):
        assert topic in text
    assert "--params-file" in text and "-r depth/image:=" in text and "--lifecycle" in text


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    code = "import sys; from gpv_pose_ros.node.pose_node import main; sys.exit(main())"
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True,
                          timeout=120)


def test_node_help_prints_usage_and_exits_without_starting():
    proc = _run("--help")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("usage: gpv-pose-node")
    assert "tf_prefix (default '')" in proc.stdout
    assert "ready" not in proc.stdout + proc.stderr


def test_node_unknown_flag_is_an_error_with_usage():
    proc = _run("--frobnicate")
    assert proc.returncode == 2
    assert "usage: gpv-pose-node" in proc.stderr and "--frobnicate" in proc.stderr
    assert "ready" not in proc.stdout + proc.stderr
