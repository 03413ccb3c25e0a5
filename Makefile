# ABPolicy runtime: the two commands are `make demo` and `make test`.
# Everything they need is installed here, idempotently: the ONNX Runtime library from the official
# `onnxruntime` wheel (PyPI) and the Python venv for train/.

SHELL := /bin/bash
.DEFAULT_GOAL := help

ORT_VERSION   := 1.31.1
CACHE         := $(CURDIR)/.cache
ORT_DIR       := $(CACHE)/onnxruntime-$(ORT_VERSION)
ORT_LIB       := $(ORT_DIR)/libonnxruntime.so.$(ORT_VERSION)
VENV          := $(CURDIR)/train/.venv
PY            := $(VENV)/bin/python
CARGO         ?= cargo
DATA          ?= $(CURDIR)/../shared/data/g1_arm_real

export ORT_DYLIB_PATH := $(ORT_LIB)

# MuJoCo (abp-mujoco-world through mujoco-rs) from the official `mujoco` wheel, linked dynamically:
# mujoco-rs's build script reads MUJOCO_DYNAMIC_LINK_DIR (the `lib/` folder holding `libmujoco.so`), and
# the binaries and tests find the library at run time through LD_LIBRARY_PATH.
MUJOCO_VERSION := 3.17.0
MUJOCO_LIB_DIR := $(CACHE)/mujoco-$(MUJOCO_VERSION)/lib
MUJOCO_LIB     := $(MUJOCO_LIB_DIR)/libmujoco.so
export MUJOCO_DYNAMIC_LINK_DIR := $(MUJOCO_LIB_DIR)
export LD_LIBRARY_PATH := $(MUJOCO_LIB_DIR)$(if $(LD_LIBRARY_PATH),:$(LD_LIBRARY_PATH))

.PHONY: help demo check-mujoco-demo paper lerobot-act test ort mujoco mesa check-mujoco-client venv venv-torch venv-lerobot wheel build lint test-rust test-rerun test-python test-lerobot test-wheel test-soak soak bench bench-python bench-sampling gpu-check-dry-run repr fixtures clean oracle check-oracle deploy-check check-circles docker-engine images image-check

help:
	@echo "make demo   - the vision turntable policy on loopback: 20 episodes async+ccr, out/demo.png (WORLD=mujoco: the MuJoCo world's)"
	@echo "make test   - run every check and test"
	@echo "make bench  - run the benchmarks (batch latency, image decode, camera preprocessing, camera round trip, tick)"
	@echo "make wheel  - build the abpolicy Python package (python/) and install it into train/.venv"
	@echo "make bench-python - abpolicy calls per second from Python against scipy and numpy"
	@echo "make bench-sampling - the DiT-sized chunk per graph layout and precision against PyTorch eager"
	@echo "make gpu-check-dry-run - every step of scripts/gpu-check.sh on the CPU, tiny settings (prints its table)"
	@echo "make oracle - regenerate models/oracle and models/oracle-vision (checked by make test)"
	@echo "make repr   - the representation tables (paper Tables 2 and 3) on $(DATA)"
	@echo "make paper  - every closed-loop table and figure of the paper in virtual time: out/paper/report.md (WORLD=mujoco: the MuJoCo world's)"
	@echo "make soak   - 30 min: server restarts, network outages, 64 mock robots + abp-client; out/soak/ (SOAK_ARGS=\"--duration 180 --restart-every 60\"; \"--vision\": the camera policy)"

## ONNX Runtime shared library, unpacked from the official wheel (the build downloads nothing else).
ort: $(ORT_LIB)
$(ORT_LIB): | $(VENV)/.ok
	@mkdir -p $(CACHE)/wheels $(ORT_DIR)
	$(PY) -m pip download --quiet --no-deps --only-binary=:all: -d $(CACHE)/wheels onnxruntime==$(ORT_VERSION)
	cd $(ORT_DIR) && $(PY) -c "import glob,zipfile,sys; \
	  w=zipfile.ZipFile(sorted(glob.glob('$(CACHE)/wheels/onnxruntime-$(ORT_VERSION)-*.whl'))[0]); \
	  [open(n.rsplit('/',1)[1],'wb').write(w.read(n)) for n in w.namelist() if n.startswith('onnxruntime/capi/libonnxruntime')]"
	@test -f $@ && echo "ONNX Runtime $(ORT_VERSION): $@"

## MuJoCo shared library, unpacked from the official `mujoco` wheel (PyPI) with the `libmujoco.so` link
## mujoco-rs links against; nothing else is downloaded.
mujoco: $(MUJOCO_LIB)
$(MUJOCO_LIB): | $(VENV)/.ok
	@mkdir -p $(CACHE)/wheels $(MUJOCO_LIB_DIR)
	$(PY) -m pip download --quiet --no-deps --only-binary=:all: -d $(CACHE)/wheels mujoco==$(MUJOCO_VERSION)
	cd $(MUJOCO_LIB_DIR) && $(PY) -c "import glob,zipfile; \
	  w=zipfile.ZipFile(sorted(glob.glob('$(CACHE)/wheels/mujoco-$(MUJOCO_VERSION)-*.whl'))[0]); \
	  open('libmujoco.so.$(MUJOCO_VERSION)','wb').write(w.read('mujoco/libmujoco.so.$(MUJOCO_VERSION)'))"
	ln -sfn libmujoco.so.$(MUJOCO_VERSION) $@
	@test -f $@ && echo "MuJoCo $(MUJOCO_VERSION): $@"

## Mesa's headless EGL (llvmpipe), which MuJoCo's offscreen camera (abp-mujoco-world's render module)
## renders with: Debian's packages, installed when missing (as root; otherwise the line to run).
MESA_PACKAGES := libegl1 libegl-mesa0 libgl1-mesa-dri
mesa:
	@dpkg -s $(MESA_PACKAGES) >/dev/null 2>&1 || { \
	  if [ "$$(id -u)" = 0 ]; then apt-get update -q >/dev/null && apt-get install -y -q $(MESA_PACKAGES) >/dev/null; \
	  else echo "MuJoCo's camera needs Mesa's EGL: sudo apt-get install $(MESA_PACKAGES)"; exit 1; fi; }

## Docker's engine and mmdebstrap (Debian's packages), installed when missing (as root; otherwise the line
## to run). The engine itself must be running: `make images` says so in one line when it is not.
DOCKER_PACKAGES := docker.io mmdebstrap
docker-engine:
	@dpkg -s $(DOCKER_PACKAGES) >/dev/null 2>&1 || { \
	  if [ "$$(id -u)" = 0 ]; then apt-get update -q >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends $(DOCKER_PACKAGES) >/dev/null; \
	  else echo "images need Docker and mmdebstrap: sudo apt-get install $(DOCKER_PACKAGES)"; exit 1; fi; }
	@docker info >/dev/null 2>&1 || { echo "images: no Docker engine answers on $${DOCKER_HOST:-/var/run/docker.sock}: start dockerd"; exit 1; }

## Runtime images of the release binaries and libonnxruntime (deploy/README.md "Images built here"):
## abp-server:cpu, abp-client, abp-loadtest, on debian:bookworm-slim or, with no registry, on a base made
## from Debian's packages. BIN_DIR=DIR takes binaries built elsewhere (no cargo build then).
images: ort docker-engine
	$(if $(BIN_DIR),,$(CARGO) build --release --quiet -p abp-server -p abp-client -p abp-loadtest)
	$(if $(BIN_DIR),BIN_DIR=$(BIN_DIR)) scripts/images.sh build

## The images on a real engine (not part of `make test`, ~30 s): the server on models/turntable-vision,
## a sim client over a Docker network, /metrics and gRPC health from the host, drain on `docker stop`.
image-check: venv docker-engine
	PY=$(PY) scripts/images.sh check

## The robot-PC binary links no MuJoCo: abp-client's normal dependency tree names no mujoco crate.
check-mujoco-client:
	@if $(CARGO) tree -p abp-client -e normal --prefix none | grep -i mujoco; then \
	  echo "abp-client depends on MuJoCo (above)"; exit 1; else echo "abp-client links no MuJoCo"; fi

## Python venv for train/ (numpy, scipy, onnx; PyTorch only for training targets).
venv: $(VENV)/.ok
$(VENV)/.ok: train/requirements.txt
	@test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r train/requirements.txt
	@touch $@

## PyTorch, onnxscript, onnxruntime, timm, h5py, pyarrow, tqdm for training/export and the Python tests
## (train/requirements-torch.txt; the PyPI torch wheel is a ~3 GB CUDA build that also runs on CPU).
venv-torch: $(VENV)/.torch-ok
$(VENV)/.torch-ok: train/requirements-torch.txt $(VENV)/.ok
	$(PY) -m pip install --quiet -r train/requirements-torch.txt
	@touch $@

## abpolicy (python/): the Rust spline math (PyO3, abi3) + the typed gRPC client as one wheel, installed
## into the venv exactly as the README says (`pip install ./python`: pip fetches maturin from PyPI and
## maturin builds the extension with cargo); train/ fits its targets with it. Its runtime dependencies
## come from python/requirements.txt first, so the package itself installs without touching numpy.
## Rebuilt only when its sources (or abp-spline's) change.
WHEEL_SRC := $(shell find python/src python/abpolicy spline/src -name '*.rs' -o -name '*.py' -o -name '*.pyi') \
  python/Cargo.toml python/pyproject.toml spline/Cargo.toml Cargo.lock
wheel: $(VENV)/.abpolicy-ok
$(VENV)/.abpolicy-ok: $(WHEEL_SRC) python/requirements-dev.txt python/requirements.txt | $(VENV)/.ok
	$(PY) -m pip install --quiet -r python/requirements-dev.txt
	$(PY) -m pip install --quiet --no-deps --force-reinstall ./python
	@touch $@

## LeRobot's own venv (train/.venv-lerobot) for the importer (python -m abp_train.import_lerobot) and its
## tests: lerobot 0.4.4 needs torch < 2.11, train/.venv runs 2.15 (train/requirements-lerobot.txt pins it
## all; the PyPI torch wheel is a CUDA build, ~8.6 GB installed, that runs on CPU). Then protobuf 7 for
## the abpolicy client (train/requirements-lerobot-grpc.txt says why it goes in without its dependents)
## and abpolicy itself, built from python/. abp_train is imported from train/ (tests and `cd train`).
LR_VENV := $(CURDIR)/train/.venv-lerobot
LR_PY   := $(LR_VENV)/bin/python
venv-lerobot: $(LR_VENV)/.ok
$(LR_VENV)/.ok: train/requirements-lerobot.txt train/requirements-lerobot-grpc.txt $(WHEEL_SRC) python/requirements.txt
	@test -x $(LR_PY) || python3 -m venv $(LR_VENV)
	$(LR_PY) -m pip install --quiet --upgrade pip
	$(LR_PY) -m pip install --quiet -r train/requirements-lerobot.txt
	$(LR_PY) -m pip install --quiet --no-deps -r train/requirements-lerobot-grpc.txt
	$(LR_PY) -m pip install --quiet --no-deps --force-reinstall ./python
	@touch $@

## The LeRobot importer: ACT and Diffusion Policy checkpoints written by LeRobot, imported, served by the
## real abp-server and compared with LeRobot's own predict_action_chunk; hostile checkpoints refused.
test-lerobot: ort venv-lerobot
	$(CARGO) build -p abp-server --bins --quiet
	cd train && $(LR_PY) -m pytest -q tests/lerobot_import

build: ort mujoco
	$(CARGO) build --workspace --release --bins

# The client's optional `rerun` feature (and abp-sim's, which forwards it) is linted and documented too.
RERUN_FEATURES := -p abp-client -p abp-sim --features abp-client/rerun,abp-sim/rerun
## Module import circles (issue 28): none between the modules of any of these crates (world only once it
## exists); scripts/import-circles.py prints each circle with an example reference per edge.
CIRCLE_CRATES := $(wildcard server client sim world mujoco-world camera piper robot proto spline loadtest repr config files metrics-http)
check-circles:
	python3 scripts/import-circles.py $(CIRCLE_CRATES)

lint: mujoco check-circles check-mujoco-client
	$(CARGO) fmt --all --check
	$(CARGO) clippy --workspace --all-targets --quiet -- -D warnings
	$(CARGO) clippy $(RERUN_FEATURES) --all-targets --quiet -- -D warnings
	RUSTDOCFLAGS="-D warnings" $(CARGO) doc --workspace --no-deps --quiet
	RUSTDOCFLAGS="-D warnings" $(CARGO) doc -p abp-client --features rerun --no-deps --quiet

# The end-to-end tests run the real binaries from target/debug: build them first.
test-rust: ort mujoco mesa
	$(CARGO) build --workspace --bins --quiet
	$(CARGO) test --workspace --quiet

## Rerun recordings (abp-client's `rerun` feature, off by default so the robot binary stays lean): the
## client's tests with the feature, then a real `abp-client run --rerun` against a real
## server read back with the rerun-sdk dataframe API (tests/rerun/). The feature's client binary is built
## for that test only; the lean default is put back in target/debug afterwards.
$(VENV)/.rerun-ok: tests/rerun/requirements.txt | $(VENV)/.ok
	$(PY) -m pip install --quiet -r tests/rerun/requirements.txt
	@touch $@
test-rerun: ort mujoco $(VENV)/.rerun-ok
	$(CARGO) test -p abp-client --features rerun --quiet
	$(CARGO) build -p abp-server --bins --quiet
	$(CARGO) build -p abp-client --features rerun --bins --quiet
	$(PY) -m pytest -q tests/rerun
	$(CARGO) build -p abp-client --bins --quiet

## The oracle model package is generated (train/scripts/make_oracle.py, onnx only) and committed.
## So is the camera oracle (train/scripts/make_oracle_vision.py -> models/oracle-vision), and the
## raw-chunk oracle with its scipy goldens and hostile graphs (train/scripts/make_raw_chunk_oracle.py).
## models/oracle-fast is models/oracle with the hoisted and unrolled layouts (abp_train.layout).
ORACLE_FAST = cd train && $(PY) -m abp_train.layout --unrolled-steps 10 --no-check
oracle: venv
	$(PY) train/scripts/make_oracle.py --out models/oracle
	$(ORACLE_FAST) --package ../models/oracle --out ../models/oracle-fast >/dev/null
	$(PY) train/scripts/make_oracle_vision.py --out models/oracle-vision
	$(PY) train/scripts/make_raw_chunk_oracle.py --out models/raw-chunk-oracle --fixtures server/tests/fixtures/raw_chunk

check-oracle: venv
	@tmp=$$(mktemp -d) && trap 'rm -rf "$$tmp"' EXIT && \
	  $(PY) train/scripts/make_oracle.py --out "$$tmp/oracle" >/dev/null && \
	  diff -r "$$tmp/oracle" models/oracle && echo "models/oracle is up to date" || \
	  { echo "models/oracle is stale: run \`make oracle\` and commit it"; exit 1; }
	@tmp=$$(mktemp -d) && trap 'rm -rf "$$tmp"' EXIT && \
	  $(PY) train/scripts/make_oracle.py --out "$$tmp/oracle" >/dev/null && \
	  ($(ORACLE_FAST) --package "$$tmp/oracle" --out "$$tmp/oracle-fast" >/dev/null) && \
	  diff -r "$$tmp/oracle-fast" models/oracle-fast && echo "models/oracle-fast is up to date" || \
	  { echo "models/oracle-fast is stale: run \`make oracle\` and commit it"; exit 1; }
	@tmp=$$(mktemp -d) && trap 'rm -rf "$$tmp"' EXIT && \
	  $(PY) train/scripts/make_oracle_vision.py --out "$$tmp/oracle-vision" >/dev/null && \
	  diff -r "$$tmp/oracle-vision" models/oracle-vision && echo "models/oracle-vision is up to date" || \
	  { echo "models/oracle-vision is stale: run \`make oracle\` and commit it"; exit 1; }
	@tmp=$$(mktemp -d) && trap 'rm -rf "$$tmp"' EXIT && \
	  $(PY) train/scripts/make_raw_chunk_oracle.py --out "$$tmp/pkg" --fixtures "$$tmp/fixtures" >/dev/null && \
	  diff -r "$$tmp/pkg" models/raw-chunk-oracle && diff -r "$$tmp/fixtures" server/tests/fixtures/raw_chunk && \
	  echo "models/raw-chunk-oracle is up to date" || \
	  { echo "models/raw-chunk-oracle is stale: run \`make oracle\` and commit it"; exit 1; }

## train/'s tests; tests/official_import serves the imported paper policy with the real abp-server.
test-python: ort venv-torch wheel
	$(CARGO) build -p abp-server --bins --quiet
	cd train && $(PY) -m pytest -q

## The abpolicy package: its stubs match the proto, then its tests (parity with scipy and a numpy CCR,
## the client against real abp-server processes, the example on a fresh abp-sim recording).
test-wheel: ort mujoco wheel
	$(CARGO) build --workspace --bins --quiet
	$(PY) python/scripts/gen_proto.py --check
	$(PY) -m pytest -q python/tests

## Deployment manifests (deploy/): Helm is not installable here, so the chart is rendered by a small Go
## program on text/template (the engine Helm uses); pytest then checks every rendered manifest, the
## compose file, the Dockerfiles and the systemd unit, and validates the manifests against the Kubernetes
## JSON schemas (kubernetes-validate, PyPI) and the systemd unit with systemd-analyze. Flags, config keys
## and metric names come from the debug binaries (--help, --print-config, a running server's /metrics),
## built here. The monitoring files (deploy/prometheus, deploy/grafana) and both metrics endpoints are
## checked with Debian's promtool and a real Prometheus against a live server and client
## (deploy/tests/test_prometheus.py). Installs Go, systemd-analyze and Prometheus (Debian golang-go,
## systemd, prometheus) if they are missing (as root; otherwise the line to run).
GO            ?= go
GOENV_DEPLOY  := GOCACHE=$(CACHE)/go-build GOPATH=$(CACHE)/go
HELM_RENDER   := $(CACHE)/bin/helm-render
DEPLOY_PY     := $(CACHE)/deploy-py
$(DEPLOY_PY)/.ok: deploy/tests/requirements.txt | $(VENV)/.ok
	rm -rf $(DEPLOY_PY) && $(PY) -m pip install --quiet --target $(DEPLOY_PY) -r $<
	@touch $@
deploy-check: ort mujoco venv $(DEPLOY_PY)/.ok
	$(CARGO) build --workspace --bins --quiet
	@missing=""; command -v $(GO) >/dev/null || missing="golang-go"; \
	  command -v systemd-analyze >/dev/null || missing="$$missing systemd"; \
	  { command -v promtool && command -v prometheus; } >/dev/null || missing="$$missing prometheus"; \
	  if [ -n "$$missing" ]; then \
	    if [ "$$(id -u)" = 0 ]; then apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing; \
	    else echo "deploy-check needs Debian's$$missing: sudo apt-get install$$missing"; exit 1; fi; fi
	cd deploy/helm/render && unformatted=$$(gofmt -l .) && { test -z "$$unformatted" || { echo "gofmt: $$unformatted"; exit 1; }; } \
	  && $(GOENV_DEPLOY) $(GO) vet ./... && $(GOENV_DEPLOY) $(GO) test -count=1 ./... \
	  && $(GOENV_DEPLOY) $(GO) build -o $(HELM_RENDER) .
	ABP_HELM_RENDER=$(HELM_RENDER) PYTHONPATH=$(DEPLOY_PY) $(PY) -m pytest -q deploy/tests

test: ort mujoco venv lint check-oracle deploy-check test-rust test-rerun test-python test-lerobot test-wheel test-soak
	@echo "make test: all checks passed"

## The DiT-sized chunk per layout and precision against PyTorch eager (README "Server"; ~10 minutes).
bench-sampling: ort mujoco venv-torch
	scripts/bench-sampling.sh

## Every step of scripts/gpu-check.sh on the CPU provider with tiny settings (not part of `make test`).
gpu-check-dry-run: ort venv-torch
	GPU_CHECK_DRY_RUN=1 scripts/gpu-check.sh

## abpolicy from Python against scipy/numpy (README "Python"): a markdown table on stdout.
bench-python: wheel
	$(PY) python/bench/bench_spline.py

bench: ort mujoco mesa venv
	$(CARGO) build --workspace --release --bins
	$(CARGO) bench --workspace

repr:
	$(CARGO) run --release --quiet -p abp-repr --bin abp-repr -- --data $(DATA) --cols 7:14 --chunk 40 --ctrl 8 --stride 40
	$(CARGO) run --release --quiet -p abp-repr --bin abp-repr -- --data $(DATA) --cols 0:14 --chunk 40 --ctrl 8 --stride 40

## The trained vision turntable policy (models/turntable-vision: two rendered cameras + joint state) on
## loopback: abp-server + abp-sim eval, 20 dynamic episodes in async + CCR with the cameras through the
## client's camera path; prints the figures, writes out/demo_report.json, out/demo.png, out/demo_frames.png.
## WORLD=mujoco serves models/mujoco-lift-vision and drives the MuJoCo world instead.
WORLD ?= kinematic
demo: ort mujoco
	WORLD="$(WORLD)" scripts/demo.sh

## The guard of models/mujoco-lift-vision: its success on ten fixed unseen seeds in the MuJoCo world
## (virtual time, async + CCR) must equal the count its README pins (over a minute of CPU: not a test).
check-mujoco-demo: ort mujoco
	scripts/check-mujoco-demo.sh

## The paper's closed-loop tables (1, 3, 4) and figures (3, 4, success vs latency and inference rate) in
## virtual time on the committed packages (TRAIN=1 retrains them first); a full run that passes regenerates
## docs/paper-results.md; fails if a cell moved outside the committed 95 % interval. About 10 min here.
## WORLD=mujoco: the same where physics is real, with the MuJoCo world's pixel policies (lift: Tables 1,
## 3, 4, Figure 3, CCR anchored to measured vs commanded joints) into docs/paper-results-mujoco.md.
paper: ort mujoco $(if $(filter 1,$(TRAIN)),wheel venv-torch)
	WORLD="$(WORLD)" scripts/paper.sh

## Issue 30 item 3, not part of `make test`: expert lifts written as a LeRobot v3.0 dataset with LeRobot's
## own API, a small ACT trained on the CPU with lerobot-train, imported (raw and fitted), served by the real
## abp-server and evaluated in virtual time, raw vs fitted + CCR, async and sync (scripts/lerobot-act.sh
## says its stages and settings; STAGES=..., EVAL_EPISODES=... pick them). Its table is in
## docs/paper-results.md, "Beyond the paper: a LeRobot ACT".
lerobot-act: ort mujoco venv-lerobot
	$(CARGO) build --release --quiet -p abp-server -p abp-sim
	LR=$(LR_VENV) scripts/lerobot-act.sh

## Soak (not part of `make test`): release abp-server (restarted every 5 min), abp-proxy (latency, two
## outages), 64 abp-loadtest mock robots and one abp-client for 30 minutes; fails on growth of RSS, fds,
## threads or streams, on lost requests and on client limits. out/soak/{report.json,samples.csv,soak.png}.
## Options go in SOAK_ARGS (scripts/soak.py --help); CARGO_TARGET_DIR is honoured. SOAK_ARGS="--vision": the
## camera policy models/turntable-vision, every robot sending its cameras (4 mock robots by default).
SOAK_BIN  := $(or $(CARGO_TARGET_DIR),$(CURDIR)/target)/release
SOAK_ARGS ?=
$(VENV)/.soak-ok: scripts/soak-requirements.txt $(VENV)/.ok
	$(PY) -m pip install --quiet -r scripts/soak-requirements.txt
	@touch $@
soak: ort mujoco $(VENV)/.soak-ok
	$(CARGO) build --release --quiet -p abp-server -p abp-client -p abp-loadtest -p abp-tests --bins
	$(PY) scripts/soak.py --bin-dir $(SOAK_BIN) $(SOAK_ARGS)

## The soak harness's own rules (leak slope, request accounting): fast, no processes.
test-soak: $(VENV)/.ok
	$(PY) -m pytest -q scripts/tests

clean:
	$(CARGO) clean
	rm -rf $(CACHE)
