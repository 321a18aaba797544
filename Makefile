# Two entry points for a fresh machine: `make demo` and `make test`. Both set up .venv first.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
DEMO ?= demo
DEMO_STEPS ?= 2000

.PHONY: setup demo test clean-demo

$(STAMP): pyproject.toml
	# headless rendering for the Meta-World evaluation (libOSMesa), where this user may install Debian packages
	if ! ldconfig -p | grep -q libOSMesa && [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libosmesa6; fi
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	# the CPU build of PyTorch first, so no dependency pulls a CUDA build
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

setup: $(STAMP)

demo: setup
	rm -rf $(DEMO)
	# the synthetic world at 320x240: hands push objects along paths the caption names, among distractors
	$(BIN)/mpi-data synth $(DEMO)/ego4d --num-videos 12 --width 320 --height 240 --texture
	$(BIN)/mpi-data ingest $(DEMO)/ego4d $(DEMO)/out --val-fraction 0.25
	$(BIN)/mpi-data validate $(DEMO)/out
	$(BIN)/mpi-data inspect $(DEMO)/out --n 8 --out $(DEMO)/sheet.png
	$(BIN)/mpi-data train --shards $(DEMO)/out --config pipelines/mpi-tiny.toml --run-dir $(DEMO)/run --max-steps $(DEMO_STEPS)
	# the probe on val beside the mean-box baseline, and a line that says how to read them
	$(BIN)/mpi-data probe --checkpoint $(DEMO)/run/last.pt --shards $(DEMO)/out

test: setup
	$(BIN)/python -m pytest -q

clean-demo:
	rm -rf $(DEMO)
