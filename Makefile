# rtrate developer entry points. `make test` and `make demo` work on a fresh clone.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp
OUT    ?= out

.PHONY: test test-vcan test-systemd test-compiled bench-vcan demo demo-offline lint bench compile uncompile wheel-compiled clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test,plot,reference,corpus]'
	touch $@

test: $(STAMP)
	$(BIN)/python -m pytest -q

# Real SocketCAN (vcan) tests: on the host if its kernel has CAN, else inside a throwaway
# qemu VM (tools/vcan-vm; kernel and initramfs cached under .cache/vcan-vm).
test-vcan: $(STAMP)
	tools/vcan-vm -- $(abspath $(BIN)/python) -m pytest tests/vcan -q -p no:cacheprovider

# The units under systemd as PID 1: a minimal Debian 12 image (cached under
# .cache/systemd-vm), rtrate installed from its wheel as systemd/README.md says, booted in
# qemu; one PASS/FAIL line per check (tools/systemd-vm, tests/systemd/guest-test.sh).
test-systemd: $(STAMP)
	tools/systemd-vm --python $(abspath $(BIN)/python)

# The live path's real-time goals on real SocketCAN (in the VM where the host has no CAN):
# rtrate run beside a raw-socket floor facing the same canplayer traffic (CPU per sensor
# frame, PD frames without an answer, latency, idle CPU), and where its CPU goes (cProfile).
# Figures only, never a gate; about 6 minutes under emulation, and 4 more for floor_ladder.py.
VCAN_PY := tools/vcan-vm --timeout 1200 -- $(abspath $(BIN)/python)
bench-vcan: $(STAMP)
	$(VCAN_PY) bench/load_vcan.py --estimator kalman --sensor-rate 500 --other-rate 2500
	$(VCAN_PY) bench/load_vcan.py --estimator isothermal --sensor-rate 1000 --other-rate 5000
	$(VCAN_PY) bench/load_vcan.py --estimator kalman --sensor-rate 1000 --other-rate 5000
	$(VCAN_PY) bench/profile_vcan.py --estimator kalman --sensor-rate 500 --other-rate 2500
	$(VCAN_PY) bench/profile_vcan.py --gc
	$(VCAN_PY) bench/backlog_read.py
	$(VCAN_PY) bench/idle_profile.py
	$(VCAN_PY) bench/idle_profile.py --loop-keepalives
	$(VCAN_PY) bench/pipeline_cost.py
	$(VCAN_PY) bench/floor_ladder.py

# The live main job: the daemon on python-can's virtual bus fed by a simulated sensor
# ECU at real pace through one brake cycle, then accuracy against truth and a plot.
demo: $(STAMP)
	@mkdir -p $(OUT)
	$(BIN)/rtrate design
	$(BIN)/rtrate demo --scenario paper --estimator kalman --out $(OUT)/demo

# The offline path of the same job: simulate, replay, evaluate, plot.
demo-offline: $(STAMP)
	@mkdir -p $(OUT)
	$(BIN)/rtrate simulate --scenario paper --seed 1 --output $(OUT)/paper.log --truth $(OUT)/paper_truth.csv
	$(BIN)/rtrate replay $(OUT)/paper.log --estimator kalman --output $(OUT)/paper_rtrate.log --csv $(OUT)/paper_rtrate.csv
	$(BIN)/rtrate evaluate $(OUT)/paper_rtrate.csv $(OUT)/paper_truth.csv
	$(BIN)/rtrate plot $(OUT)/paper_rtrate.csv $(OUT)/paper_truth.csv --output $(OUT)/paper.png

lint: $(STAMP)
	$(BIN)/python -m pip install --quiet -e '.[lint]'
	$(BIN)/python -m ruff check rtrate tests bench
	$(BIN)/python -m mypy rtrate

bench: $(STAMP)
	$(BIN)/python bench/replay_throughput.py
	$(BIN)/python bench/kalman_step.py
	$(BIN)/python bench/accuracy.py

# The Kalman estimator's modules as C extensions (mypyc, setup.py COMPILED) beside their
# sources in this checkout: the same output, a faster step. Needs mypy and a C compiler;
# `make uncompile` goes back to pure Python (a stale extension would shadow an edited .py).
compile: $(STAMP)
	$(BIN)/python -m pip install --quiet mypy
	RTRATE_COMPILE=1 $(BIN)/python setup.py --quiet build_ext --inplace

# The gateway's wheel with the Kalman modules compiled (tools/build-wheel --compiled): for
# this venv's Python and this machine's architecture, into $(OUT)/wheels.
wheel-compiled: $(STAMP)
	$(BIN)/python -m pip install --quiet mypy wheel 'setuptools>=68'
	tools/build-wheel --compiled $(OUT)/wheels $(abspath $(BIN)/python)

uncompile:
	rm -f rtrate/estimators/*.so rtrate/estimators/kalman/*.so rtrate/*__mypyc.*.so *__mypyc.*.so

# The compiled build gives what the source gives: a Kalman replay of a simulated log, byte
# for byte, and the estimator, pipeline and replay tests, with the modules compiled; then
# back to pure Python (CI runs it after make test). Then the gateway's compiled wheel
# (make wheel-compiled), installed apart from the checkout: its modules are the compiled
# ones and its replay of the same log is the same, byte for byte.
COMPILED_TESTS := tests/test_kalman.py tests/test_kalman_core.py tests/test_kalman_truth.py \
	tests/test_pipeline.py tests/test_replay.py tests/test_golden.py tests/test_steady_runs.py
CMP := $(OUT)/compiled-check
test-compiled: $(STAMP)
	@mkdir -p $(CMP)
	$(MAKE) uncompile
	$(BIN)/python -m rtrate.cli simulate --scenario abs --seed 2 --output $(CMP)/abs.log --truth $(CMP)/truth.csv
	$(BIN)/python -m rtrate.cli replay $(CMP)/abs.log --estimator kalman --output $(CMP)/pure.log --csv $(CMP)/pure.csv --quiet
	$(MAKE) compile
	$(BIN)/python -c 'import sys, rtrate.estimators.kalman.core as m; sys.exit(None if m.__file__.endswith(".so") else "not compiled: " + m.__file__)'
	$(BIN)/python -m rtrate.cli replay $(CMP)/abs.log --estimator kalman --output $(CMP)/compiled.log --csv $(CMP)/compiled.csv --quiet
	status=0; cmp $(CMP)/pure.log $(CMP)/compiled.log && cmp $(CMP)/pure.csv $(CMP)/compiled.csv \
		&& $(BIN)/python -m pytest -q -p no:cacheprovider $(COMPILED_TESTS) || status=$$?; \
		$(MAKE) uncompile; exit $$status
	rm -rf $(CMP)/wheels $(CMP)/site
	$(MAKE) wheel-compiled OUT=$(CMP)
	$(BIN)/python -m pip install --quiet --no-deps --target $(CMP)/site $(CMP)/wheels/rtrate-*.whl
	cd $(CMP) && PYTHONPATH=site $(abspath $(BIN)/python) -c 'import rtrate.estimators.kalman.core as m; print(m.__file__)' \
		| grep -E '/site/rtrate/.*\.so$$'
	cd $(CMP) && PYTHONPATH=site $(abspath $(BIN)/python) -m rtrate.cli replay abs.log --estimator kalman --output wheel.log --csv wheel.csv --quiet
	cmp $(CMP)/pure.log $(CMP)/wheel.log && cmp $(CMP)/pure.csv $(CMP)/wheel.csv

clean:
	rm -rf $(OUT) .pytest_cache .hypothesis
