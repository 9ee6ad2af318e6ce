# One-command set-up: `make demo` and `make test` both install into .venv first.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
PIP    := $(PY) -m pip
STAMP  := $(VENV)/.install-stamp

.PHONY: install demo test test-fast test-realtime lint policies references bench clean firmware-tools \
	browser

install: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip
	$(PIP) install --quiet -c constraints.txt -e '.[offline,viz,parquet,console,test]'
	$(PY) -c "from flight_server.core import warm_kernels; warm_kernels()"  # compile the kernels once
	touch $(STAMP)

demo: install
	$(VENV)/bin/hil demo

test: install firmware-tools browser
	$(PY) -m pytest -q

test-fast: install
	$(PY) -m pytest -q -m "not integration and not slow"

# The hover's tick gaps (tests/system/test_flight_server.py), judged on timing alone: run on a
# quiet host (no other load, no hypervisor steal). The fault flights of the real processes
# are in `make test`.
test-realtime: install
	$(PY) -m pytest -q -m realtime

lint: install
	$(VENV)/bin/ruff check .
	$(VENV)/bin/mypy

references: install
	$(VENV)/bin/rtmpc plan --all --out references

# `rtmpc train --all`: the saccade with the full budget and its overrides, its size sweep
# (8-64 neurons) with BC for up to 2000 epochs, the rest of the library with the library
# budget (docs/imitation.md): about 2 hours on 2 cores.
# `make policies RIG=path/RIG.toml` (a scenario from `rtmpc identify`): the same library
# trained for that rig (`rtmpc train --all --rig`, docs/bringup.md) into RIG_POLICIES
# (default policies/RIGNAME/; point configs/lab.toml's [paths] policies at it).
# the library's policies whose monitor holds the expert over the family's rigs (below); not
# the hover: 32 expert flights of its 34 s take ~2 h, and no held-out experiment flies it
LIBRARY_POLICIES := saccade repeated_saccade x_shape plus_shape figure8 circle flip flips_10
RIG ?=
RIG_POLICIES ?= policies/$(basename $(notdir $(RIG)))
policies: install
ifeq ($(strip $(RIG)),)
	$(VENV)/bin/rtmpc train --all --out policies
	# the ten flips' monitor holds the expert's envelope over 16 more emulator flights
	# (docs/results/findings.md, "Ten flips")
	$(VENV)/bin/rtmpc refresh-monitor policies/flips_10.npz --expert-seeds 16 \
		--expert-first-seed 100 --add
	# every library monitor holds the expert's envelope over 32 training rigs of the family
	# (the chain's envelope_rigs; docs/results/findings.md, "The monitor's tube over the
	# family's rigs")
	$(VENV)/bin/rtmpc refresh-monitor $(LIBRARY_POLICIES:%=policies/%.npz) \
		--expert-seeds 32 --expert-first-seed 300 --expert-rigs --add
else
	$(VENV)/bin/rtmpc train --all --rig $(RIG) --out $(RIG_POLICIES)
	# as above, the expert flights on the identified rig with its body as the expert's model
	# (refresh-monitor reads both from the artifact's provenance)
	$(VENV)/bin/rtmpc refresh-monitor $(RIG_POLICIES)/flips_10.npz --expert-seeds 16 \
		--expert-first-seed 100 --add
	$(VENV)/bin/rtmpc refresh-monitor $(LIBRARY_POLICIES:%=$(RIG_POLICIES)/%.npz) \
		--expert-seeds 32 --expert-first-seed 300 --expert-rigs --add
endif

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .mypy_cache .ruff_cache

# Cross tools for firmware/ and `rtmpc export-c` (docs/embedded.md): Debian's packages,
# installed only when missing (as root).
firmware-tools:
	@command -v arm-none-eabi-gcc >/dev/null && command -v qemu-system-arm >/dev/null \
		&& test -f /usr/lib/arm-none-eabi/newlib/libc.a || { \
		apt-get update && apt-get install -y gcc-arm-none-eabi libnewlib-arm-none-eabi \
			qemu-system-arm; }

# Headless Chromium for the console's browser test (tests/system/test_console_browser.py,
# driven by Playwright with this executable): Debian's package, installed only when missing
# (as root).
browser:
	@command -v chromium >/dev/null || { apt-get update && apt-get install -y chromium; }
