# The few commands people type. Each target sets up .venv on first use.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp
OUT    ?= out/demo

.PHONY: demo experiments test lint bench kernels deploy-check interop clean

$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; assert sys.version_info >= (3, 11), "Python >= 3.11 is required, found " + sys.version.split()[0]'
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[all,test,dev]'
	@touch $(STAMP)

demo: $(STAMP)
	$(BIN)/cds demo --out $(OUT)

# The full tables and the success maps: the shipped spec through `cds sweep` (about an
# hour on 2 cores; --resume picks up an interrupted run), then docs/sweeps-paper/ and the
# README's caption under the map. RAY_ADDRESS=HOST:PORT runs it on a cluster.
experiments: $(STAMP)
	$(BIN)/cds sweep sweeps/paper.toml --out out/sweeps/paper --model $(OUT)/grasp_set.json --resume
	$(BIN)/cds sweep report out/sweeps/paper/trials.parquet --out docs/sweeps-paper --model $(OUT)/grasp_set.json --caption README.md

# One worker a core (pytest-xdist); the tests on the session's Ray cluster share one worker.
test: $(STAMP)
	$(BIN)/python -m pytest -q -n auto --dist loadgroup

lint: $(STAMP)
	$(BIN)/ruff check cds_service tests robots clients docker interop
	$(BIN)/mypy
	$(BIN)/hadolint docker/Dockerfile docker/check/router/Dockerfile
	$(BIN)/check-jsonschema --builtin-schema vendor.compose-spec docker/compose.yaml docker/compose.tls.yaml docker/check/compose.check.yaml
	$(BIN)/python robots/build_icub_cds.py --check

bench: $(STAMP)
	$(BIN)/cds bench lasa --jobs 2 --json out/bench/lasa.json
	$(BIN)/cds bench gmr
	$(BIN)/cds bench cds
	$(BIN)/cds bench ik
	$(BIN)/cds bench loop
	$(BIN)/cds bench alphabeta --json out/bench/alphabeta.json

# The demo's demonstrations learned under each OpenBLAS kernel (Haswell, Prescott, and SkylakeX where
# the CPU has AVX-512), each in a process of its own, and the learned fields compared (docs/benchmarks.md).
kernels: $(STAMP)
	$(BIN)/cds bench kernels --demo-trials 20 --out out/bench/kernels

# The image built and the compose stack run for real (docs/deployment.md); needs dockerd.
deploy-check: $(STAMP)
	PATH="$(CURDIR)/$(BIN):$$PATH" bash docker/check/deploy-check.sh

# ROS 2 peers on other eclipse-zenoh releases (a virtualenv each, docs/ros2.md#versions)
# drive the service: the oldest 1.x whose Python binding has liveliness, the one rmw_zenoh shipped for Jazzy before 1.8.0
# (1.8.0 itself has no Linux x86_64 wheel for Python 3.9+), and the next newer.
ZENOH_INTEROP ?= 1.1.0 1.7.1 1.9.0
interop: $(STAMP)
	@for v in $(ZENOH_INTEROP); do \
	  venv=.venv-zenoh-$$v; \
	  [ -x $$venv/bin/python ] || { $(PYTHON) -m venv $$venv && \
	    $$venv/bin/python -m pip install --quiet --disable-pip-version-check "eclipse-zenoh==$$v" rosbags xxhash; } || exit 1; \
	  echo "== eclipse-zenoh $$v"; \
	  CDS_INTEROP_PYTHON=$(CURDIR)/$$venv/bin/python $(BIN)/python -m pytest -q -s tests/test_interop.py || exit 1; \
	done

clean:
	rm -rf $(VENV) .venv-zenoh-* out .pytest_cache
