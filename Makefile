# make demo / make test work on a fresh clone: they create .venv on first use and install into it.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test install bench lint dialect paper-runs clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# The CPU build of torch from this machine's disk first, so the range in pyproject.toml is met.
	$(PY) -m pip install -q torch==2.13.0
	# bench: CasADi (the benchmark's peer) and py-spy; campaign: Ray. The companion itself needs none.
	$(PY) -m pip install -q -e '.[train,dev,bench,campaign]'
	# MAVProxy for the ground-station tests, without the GUI stack it pulls in (vtk, opencv: ~1 GB)
	# that its console mode never imports; its runtime needs (pyserial, defusedxml) are in [dev].
	$(PY) -m pip install -q --no-deps 'MAVProxy==1.8.75'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/companion demo

test: $(STAMP)
	$(PY) -m pytest -q

bench: $(STAMP)
	$(VENV)/bin/companion bench model

paper-runs: $(STAMP)
	$(VENV)/bin/companion paper-runs

# Regenerate the ESC_INFO / ESC_STATUS messages that pymavlink's PyPI build leaves out.
dialect: $(STAMP)
	cd companion/link && ../../$(PY) -m pymavlink.tools.mavgen --lang=Python3 --wire-protocol=2.0 \
		--output=esc_messages_gen.py esc_messages.xml

lint: $(STAMP)
	$(VENV)/bin/ruff check companion sitl tests

clean:
	rm -rf $(VENV) build *.egg-info
