# kinfuse: `make demo` sets everything up and runs the pipeline on sample_data/; `make test` tests.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
KINFUSE := $(VENV)/bin/kinfuse
STAMP := $(VENV)/.installed
DEMO_OUT := out/demo

.PHONY: demo test bench bench-full lint sample-data sample-room system-deps clean

# open3d's wheel links against libusb-1.0; install it when we can, else say what to install.
system-deps:
	@if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	    echo "installing libusb-1.0-0 (needed by open3d)"; \
	    (apt-get update -qq && apt-get install -y -qq libusb-1.0-0) >/dev/null; \
	  else \
	    echo "open3d needs the system library libusb-1.0: install it (Debian/Ubuntu: sudo apt-get install libusb-1.0-0) and run make again"; exit 1; \
	  fi; \
	fi

$(STAMP): pyproject.toml | system-deps
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q -p no:cacheprovider

# The long fuzz run (docs/robustness.md): 350 seeded cases per in-process target (15 readers and
# subcommands, and issue 26's outputs-naming-inputs, degenerate bodies, units and wire: 6,650)
# and 116 per process family (signals at chosen moments, stalled and closed pipes, endless
# inputs: 348 real processes); `make test` runs a slice of it (tests/test_fuzz_cli.py).
fuzz: $(STAMP)
	$(PY) -m tests.fuzz.run 350

lint: $(STAMP)
	$(VENV)/bin/ruff check kinfuse tests benchmarks
	$(VENV)/bin/lint-imports

# `make bench`: the quick run, within 12 minutes on a 2-core machine; `make bench-full`: every
# figure the issues' "Done when" needs, however long. Both print measurements and write
# benchmarks/RESULTS.md (targets there, each section saying which run it is from).
bench: $(STAMP)
	$(PY) -m benchmarks.run

bench-full: $(STAMP)
	KINFUSE_BENCH_FULL=1 $(PY) -m benchmarks.run --full

# The paper's set-up, simulated: 2 sensors ~90 degrees apart, calibration boxes, 2 people (the
# scene has 1 unless --people), 20 s of
# body streams, depth once a second for the last 6 s (for ICP). Bit for bit the same every time.
sample-data: $(STAMP)
	SOURCE_DATE_EPOCH=1765497600 $(KINFUSE) --quiet record --device sim --scene paper --seed 0 \
	  --people 2 --seconds 20 --depth-fps 1 --depth-from 14 --no-ir --out sample_data --force
	@du -sh sample_data

# A display in a room (issue 23, docs/surfaces.md): 3 sensors, one person who walks, looks,
# points with either hand, waves, scratches the head, puts the hands on the hips and touches the
# display; body streams only. truth/surfaces.json is the display, copied to surfaces.json.
sample-room: $(STAMP)
	SOURCE_DATE_EPOCH=1765497600 $(KINFUSE) --quiet record --device sim --scene display --seed 0 \
	  --no-depth --out sample_data/room --force
	cp sample_data/room/truth/surfaces.json sample_data/room/surfaces.json
	@du -sh sample_data/room

# The main job on sample_data/: calibrate (ICP on depth, from the skeletons), fuse to JSONL and
# MCAP, then score against the simulator's ground truth and draw a top view.
demo: $(STAMP)
	@mkdir -p $(DEMO_OUT)
	$(KINFUSE) calibrate sample_data -o $(DEMO_OUT)/extrinsics.json --report $(DEMO_OUT)/calibration.png
	$(KINFUSE) fuse sample_data/*.bodies.jsonl -e $(DEMO_OUT)/extrinsics.json -o $(DEMO_OUT)/fused.jsonl
	$(KINFUSE) fuse sample_data/*.bodies.jsonl -e $(DEMO_OUT)/extrinsics.json -o $(DEMO_OUT)/fused.mcap --with-inputs
	$(KINFUSE) inspect $(DEMO_OUT)/fused.jsonl $(DEMO_OUT)/extrinsics.json --truth sample_data --plot $(DEMO_OUT)/top_view.png
	@echo
	@echo "outputs in $(DEMO_OUT)/:"
	@echo "  extrinsics.json   sensor poses (calibration.png: the point clouds before/after the depth refinement)"
	@echo "  fused.jsonl       one line per frame of fused people (try: head -3 $(DEMO_OUT)/fused.jsonl | jq .)"
	@echo "  fused.mcap        open in Foxglove (File > Open local file), add a 3D panel on /fused/scene"
	@echo "  top_view.png      sensors, fields of view and the fused people's paths"

clean:
	rm -rf $(VENV) $(DEMO_OUT) .pytest_cache
