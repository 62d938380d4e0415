# RoadRunner Fleet: every entry point sets itself up on a fresh machine (Rust toolchain and
# Python 3 are the only prerequisites).
#
#   make demo    the main job
#   make test    everything CI checks (.ci/run calls it)
#   make bench   the benchmarks, printed as tables (record results in BENCHMARKS.md)

SHELL := /bin/bash
.DEFAULT_GOAL := help

VENV       := $(CURDIR)/.venv
SETUP_STAMP := $(VENV)/.rr-setup-stamp

# tch/torch-sys take libtorch from the project venv's torch package (torch==2.13.0, the version
# tch 0.26 checks for); the venv's python must come first on PATH for that lookup.
export LIBTORCH_USE_PYTORCH := 1
export PATH := $(VENV)/bin:$(PATH)
export RR_PYTHON := $(VENV)/bin/python
export CARGO_TERM_COLOR ?= always

DEMO_OUT ?= $(CURDIR)/out/demo
REPORT_OUT ?= $(CURDIR)/out/xracer-report
LABEL_OUT ?= $(CURDIR)/out/hindsight-report

.PHONY: help setup build test lint unit demo demo-components bench xracer-report hindsight-report roadrunner-report clean distclean

help:
	@echo "make demo | make test | make bench | make build | make demo-components | make clean"

$(SETUP_STAMP): requirements.txt requirements.lock scripts/setup-python scripts/convert-efficientnet-weights
	scripts/setup-python

setup: $(SETUP_STAMP)

build: setup
	cargo build --release --workspace --bins

lint: setup
	cargo fmt --all -- --check
	cargo clippy --workspace --all-targets --locked -- -D warnings

unit: setup
	cargo test --workspace --locked

test: lint unit

# The flywheel on localhost (tests/src/bin/rr-demo.rs): three simulated vehicles drive and
# upload, the hub (also the Zenoh router) ingests, labels, trains, gates, registers and rolls
# the model out canary -> default on shadow-mode evidence; a summary table at the end.
FLYWHEEL_OUT ?= $(CURDIR)/out/flywheel
FLEET_BINS := -p rr-hub -p rr-edge -p rr-training-jobs -p rr-model-registry -p rr-tests
demo: setup
	cargo build --release --locked $(FLEET_BINS) --bins
	target/release/rr-demo --out $(FLYWHEEL_OUT)

# Each component on its own: recording, simulator, X-Racer, hindsight dataset, evaluation, a
# short training run.
demo-components: setup
	cargo build --release --locked -p rr-gridmap -p rr-sim -p rr-xracer -p rr-hindsight -p rr-training-jobs --bins
	target/release/rr-recording demo --out $(DEMO_OUT)
	target/release/rr-sim record --world oak-savanna:7 --route trail --duration 10s --preset cpu \
	  --out $(DEMO_OUT)/sim_oak-savanna-7.mcap
	target/release/rr-recording info $(DEMO_OUT)/sim_oak-savanna-7.mcap
	target/release/rr-sim gallery --world oak-savanna:7 --duration 10s --at 6s --preset cpu \
	  --out $(DEMO_OUT)/gallery
	target/release/rr-sim map --world oak-savanna:7 --duration 10s --size 300 \
	  --out $(DEMO_OUT)/gallery/map.png
	target/release/rr-xracer run $(DEMO_OUT)/sim_oak-savanna-7.mcap --out $(DEMO_OUT)/xracer.mcap
	target/release/rr-xracer report --drive $(DEMO_OUT)/sim_oak-savanna-7.mcap
	target/release/rr-dataset build --root $(DEMO_OUT)/datasets --drive $(DEMO_OUT)/sim_oak-savanna-7.mcap \
	  --xracer $(DEMO_OUT)/xracer.mcap --preset cpu | tee $(DEMO_OUT)/dataset.txt
	target/release/rr-dataset show --root $(DEMO_OUT)/datasets $$(awk '/^snapshot/ {print $$2}' $(DEMO_OUT)/dataset.txt)
	target/release/rr-eval --root $(DEMO_OUT)/datasets --snapshot $$(awk '/^snapshot/ {print $$2}' $(DEMO_OUT)/dataset.txt) \
	  --split val --reference hindsight --sources xracer,truth --out $(DEMO_OUT)/eval
	@echo "evaluation report: $(DEMO_OUT)/eval/report.md"
	rm -rf $(DEMO_OUT)/model
	target/release/rr-train fit --root $(DEMO_OUT)/datasets --snapshot $$(awk '/^snapshot/ {print $$2}' $(DEMO_OUT)/dataset.txt) \
	  --preset cpu --steps 60 --batch-size 4 --max-val-samples 20 --out $(DEMO_OUT)/model
	target/release/rr-eval --root $(DEMO_OUT)/datasets --snapshot $$(awk '/^snapshot/ {print $$2}' $(DEMO_OUT)/dataset.txt) \
	  --split val --reference hindsight --model $(DEMO_OUT)/model --sources xracer \
	  --out $(DEMO_OUT)/eval-model --compare-md $(DEMO_OUT)/eval-model/compare.md
	@echo "model artifact: $(DEMO_OUT)/model (a 60-step demo model; see roadrunner/README.md for the trained results)"

# Label fidelity in hindsight/README.md: the held-out drive (test seed 9001) mapped by X-Racer on
# the paper's 100 m grid, its hindsight labels and X-Racer's online maps both scored against the
# simulator's truth, ahead of the vehicle, per 5 m band.
hindsight-report: setup
	cargo build --release --locked -p rr-sim -p rr-xracer -p rr-hindsight --bins
	rm -rf $(LABEL_OUT) && mkdir -p $(LABEL_OUT)
	target/release/rr-sim record --world oak-savanna:9001 --route trail --duration 40s \
	  --preset cpu --out $(LABEL_OUT)/heldout.mcap
	target/release/rr-xracer run $(LABEL_OUT)/heldout.mcap --preset paper --out $(LABEL_OUT)/xracer.mcap
	target/release/rr-dataset build --root $(LABEL_OUT)/datasets --drive $(LABEL_OUT)/heldout.mcap \
	  --xracer $(LABEL_OUT)/xracer.mcap --preset paper --truth-only \
	  --split world --test-world oak-savanna:9001 | tee $(LABEL_OUT)/dataset.txt
	target/release/rr-eval --root $(LABEL_OUT)/datasets --snapshot $$(awk '/^snapshot/ {print $$2}' $(LABEL_OUT)/dataset.txt) \
	  --split test --reference truth --sources xracer,hindsight --region ahead \
	  --out $(LABEL_OUT)/eval --compare-md $(LABEL_OUT)/fidelity.md
	python3 scripts/splice-section hindsight/README.md fidelity $(LABEL_OUT)/fidelity.md

# X-Racer's accuracy table in xracer/README.md: a held-out drive (test seed 9001, never used
# while tuning) against the simulator's truth.
xracer-report: setup
	cargo build --release --locked -p rr-sim -p rr-xracer --bins
	mkdir -p $(REPORT_OUT)
	target/release/rr-sim record --world oak-savanna:9001 --route trail --duration 40s \
	  --preset cpu --out $(REPORT_OUT)/heldout.mcap
	target/release/rr-xracer report --drive $(REPORT_OUT)/heldout.mcap --preset cpu \
	  --out $(REPORT_OUT)/accuracy.md
	python3 scripts/splice-section xracer/README.md accuracy $(REPORT_OUT)/accuracy.md

# RoadRunner against X-Racer in roadrunner/README.md: drives in 25 training worlds and the
# held-out world oak-savanna:9001, the cpu-preset model trained on them (12,000 steps and 3,000
# more from its weights by default, the published model: about 2.5 hours on this 2-core machine,
# most of it recording, trunk features and training), scored on the held-out world.
RESULTS_OUT ?= $(CURDIR)/out/roadrunner-results
roadrunner-report: setup
	cargo build --release --locked -p rr-sim -p rr-xracer -p rr-hindsight -p rr-training-jobs --bins
	scripts/roadrunner-report $(RESULTS_OUT)

bench: setup
	cargo build --release --locked $(FLEET_BINS) --bins
	cargo bench --locked -p rr-gridmap -p rr-sim -p rr-xracer -p rr-hindsight -p rr-roadrunner -p rr-edge -p rr-hub -p rr-tests --benches

clean:
	cargo clean

distclean: clean
	rm -rf $(VENV) out
