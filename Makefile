# annmpc: every target creates the virtualenv on first use (make setup).
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
ANNMPC  := $(BIN)/annmpc
OUT     := build

.PHONY: setup firmware sil selftest budget reproduce bench test clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	@# bytecode for the editable install, as pip writes it for a regular one: with
	@# PYTHONDONTWRITEBYTECODE set (many containers) every command would compile its modules again
	$(BIN)/python -m compileall -q python/annmpc > /dev/null
	touch $(STAMP)

MANIFEST := firmware_c/generated/manifest.json

# make firmware PROFILE=hardware HORIZON=3: the network for this plant on the delay-compensated FS-MPC
FIRMWARE_ARGS = $(if $(PROFILE),--profile $(PROFILE)) $(if $(HORIZON),--horizon $(HORIZON))

firmware: $(STAMP)
	$(ANNMPC) firmware $(FIRMWARE_ARGS)

# sil and budget read the generated firmware; make it first on a fresh clone
$(MANIFEST): $(STAMP)
	$(ANNMPC) firmware

sil: $(MANIFEST)
	$(ANNMPC) sil

selftest: $(MANIFEST)
	$(ANNMPC) selftest --targets host,cortex-m4

budget: $(MANIFEST)
	$(ANNMPC) budget

reproduce: $(STAMP)
	$(ANNMPC) reproduce

bench: $(STAMP)
	$(BIN)/python -m annmpc.bench --out $(OUT)/bench.json

test: $(STAMP)
	$(BIN)/python -m pytest -n 2

clean:
	rm -rf $(OUT) firmware_c/generated
