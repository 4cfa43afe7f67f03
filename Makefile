# dpsr developer targets. `make test` is what CI runs; `make demo` is the newcomer's first command.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
DEMO   ?= demo

.PHONY: install test demo bench clean

install: $(STAMP)

# The constraints file pins torch to the release whose CPU wheel lies on this machine's disk.
$(STAMP): pyproject.toml requirements/constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q -c requirements/constraints.txt -e ".[dev]"
	touch $(STAMP)

test: install
	$(BIN)/python -m pytest -q

demo: install
	$(BIN)/dpsr synth $(DEMO)/corridor --scene corridor --frames 120 --size 320x240 --overwrite
	$(BIN)/dpsr info $(DEMO)/corridor --gt $(DEMO)/corridor
	@echo "demo scene: $(DEMO)/corridor (images/, depth/, groundtruth.txt, intrinsics.json, transforms.json)"

bench: install
	$(BIN)/python benchmarks/synth_speed.py

clean:
	rm -rf $(DEMO) .pytest_cache
