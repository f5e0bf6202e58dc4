"""Setup for the gpv_pose ament_python package (colcon-buildable and pip-installable)."""

import importlib.util
import sys
from glob import glob
from pathlib import Path

from setuptools import Extension, find_namespace_packages, setup

PACKAGE = "gpv_pose"
NATIVE = "gpv_pose_core/model/ops/native"


def _native_kernels() -> list[Extension]:
    """One shared library of the C kernels per instruction-set level of this architecture
    (``gpv_pose_core/model/ops/isa.py``, loaded by path: torch need not be installed yet).
    They are plain C libraries loaded with ctypes, built like extensions so that pip, colcon and
    editable installs all compile them; ``optional``: without a compiler the install still
    succeeds and the kernels are compiled at first use, or torch runs instead."""
    spec = importlib.util.spec_from_file_location(
        "_gpv_isa", Path(__file__).parent / "gpv_pose_core/model/ops/isa.py")
    isa = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = isa  # dataclasses look their module up there
    spec.loader.exec_module(isa)
    tag = isa.source_tag_flag((Path(__file__).parent / NATIVE / "gcn3d_kernels.c").read_bytes())
    return [
        Extension(
            f"{NATIVE.replace('/', '.')}.{isa.library_stem(level)}",
            sources=[f"{NATIVE}/gcn3d_kernels.c"],
            extra_compile_args=[*isa.COMMON_FLAGS, *level.compile_flags, tag],
            extra_link_args=["-fopenmp"],
            libraries=["m"],
            optional=True,
        )
        for level in isa.levels_for()
    ]


setup(
    name=PACKAGE,
    version="0.1.0",
    description="Category-level 6D object pose and size estimation (GPV-Pose) with a ROS 2 node",
    # Namespace discovery so the data-only folders (packaged weights, C sources) are packages too.
    packages=find_namespace_packages(
        include=["gpv_pose_core*", "gpv_pose_ros*", "msg_adapters*"], exclude=["*.__pycache__"]
    ),
    package_data={
        "gpv_pose_core.model.weights": ["*.safetensors", "*.json", "*.md"],
        "gpv_pose_core.model.ops.native": ["*.c"],
    },
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/launch", glob("launch/*.launch.py")),
        (f"share/{PACKAGE}/config", glob("config/*.yaml") + glob("config/*.xml")),
    ],
    ext_modules=_native_kernels(),
    python_requires=">=3.10",
    install_requires=[
        "setuptools",
        "numpy>=1.24",
        "torch==2.13.0",
        "safetensors>=0.4",
        "opencv-python-headless>=4.8",
        "tqdm>=4.60",
        "pyyaml>=6",
        "scipy>=1.10",
        # numpy's BLAS kept off the cores torch needs (model.hardware)
        "threadpoolctl>=3.1",
        "trimesh>=4",
        "embreex>=2.17",
        "matplotlib>=3.7",
        "rosbags>=0.10",
        "ros-jazzy-rclpy[fastrtps]",
        "ros-jazzy-common-interfaces",
    ],
    extras_require={"test": ["pytest>=8", "pytest-timeout>=2", "ruff>=0.5", "mypy>=1.10"]},
    zip_safe=True,
    entry_points={
        "console_scripts": [
            "gpv-pose = gpv_pose_ros.cli:main",
            "gpv-pose-node = gpv_pose_ros.node.pose_node:main",
            "gpv_pose_node = gpv_pose_ros.node.pose_node:main",
        ],
    },
)
