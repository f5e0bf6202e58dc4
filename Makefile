# Every target does its own set-up on a fresh machine (a virtual environment in .venv).
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.gpv-pose-installed
# A fresh ROS domain per make invocation, so parallel runs and leftover nodes never cross-talk.
export ROS_DOMAIN_ID ?= $(shell python3 -c "import random; print(random.randint(1, 101))")

.PHONY: setup demo test lint bench bench-node clean

setup: $(STAMP)

$(STAMP): setup.py requirements.txt gpv_pose_core/model/ops/native/gcn3d_kernels.c $(shell find interfaces -type f 2>/dev/null)
	python3 -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# torch pinned first: the CPU build of 2.13.0 (other spellings may fetch a multi-GB CUDA build)
	$(BIN)/pip install -q -r requirements.txt
	$(BIN)/pip install -q -e '.[test]'
	# vision_msgs / tf2_msgs have no Jazzy wheel: built from interfaces/ (a no-op once importable)
	bash scripts/build_interfaces.sh $(VENV)
	touch $(STAMP)

demo: setup
	$(BIN)/gpv-pose demo

lint: setup
	$(BIN)/ruff check gpv_pose_core msg_adapters gpv_pose_ros test launch setup.py
	$(BIN)/mypy gpv_pose_core msg_adapters gpv_pose_ros

test: lint
	$(BIN)/python -m pytest -m "not slow" -q

bench: setup
	$(BIN)/gpv-pose bench

bench-node: setup
	$(BIN)/gpv-pose bench --node

clean:
	rm -rf $(VENV) build install log *.egg-info
