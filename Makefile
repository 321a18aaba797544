# Two entry points for a fresh machine: `make demo` and `make test`. Both set up .venv first, exactly as uv.lock says.
PY ?= python3
UV_VERSION := 0.13.15
UV_DIR := .uv
UV := UV_PYTHON_DOWNLOADS=never $(UV_DIR)/bin/uv
VENV := .venv
BIN := $(VENV)/bin
LATEST := .venv-latest
DEMO ?= demo
DEMO_STEPS ?= 2000

.PHONY: setup lock lock-check test-latest demo test clean-demo

# uv itself, pinned, in a folder of its own (pip installs it; nothing else comes from pip)
$(UV_DIR)/bin/uv:
	$(PY) -m pip install --quiet --disable-pip-version-check --target $(UV_DIR) uv==$(UV_VERSION)

setup: $(UV_DIR)/bin/uv
	# Debian packages, where this user may install them: libOSMesa for the Meta-World evaluation's headless rendering,
	# chromium for the browser test of the FiftyOne App (Playwright drives it; Playwright's own browser download is
	# not used)
	missing=""; ldconfig -p | grep -q libOSMesa || missing="libosmesa6"; \
	command -v chromium >/dev/null || missing="$$missing chromium"; \
	if [ -n "$$missing" ] && [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing; fi
	# the project (editable), every extra and the test tools, at the locked versions; anything else is removed.
	# Compiled to bytecode once here (a minute, then seconds), so that no command compiles torch's and
	# transformers' sources at every start where Python may not write its own .pyc files (PYTHONDONTWRITEBYTECODE)
	$(UV) sync --frozen --all-extras --compile-bytecode --python $(PY)
	$(BIN)/python -m compileall -q cli.py mpi_data

# re-resolve every dependency to the newest release pyproject.toml allows and write uv.lock
lock: $(UV_DIR)/bin/uv
	$(UV) lock --upgrade --python $(PY)

# fails when pyproject.toml and uv.lock disagree
lock-check: $(UV_DIR)/bin/uv
	$(UV) lock --check --python $(PY)

# drift check, not part of CI: the newest releases pyproject.toml allows, without the lock, and the whole suite
test-latest: $(UV_DIR)/bin/uv
	rm -rf $(LATEST)
	$(UV) venv --quiet --python $(PY) $(LATEST)
	$(UV) pip install --quiet --python $(LATEST)/bin/python --upgrade -e '.[test]'
	$(UV) pip list --python $(LATEST)/bin/python > $(LATEST)/versions.txt
	$(LATEST)/bin/python -m pytest -q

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
	# one pytest worker per core (the Ray tests share one, and one cluster); the slowest tests are listed at the end,
	# the first place to look when the suite grows slow
	$(BIN)/python -m pytest -q -n auto --dist loadgroup --durations=20

clean-demo:
	rm -rf $(DEMO)
