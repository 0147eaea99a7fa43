# flowkit: `make demo` and `make test` install what is missing (.venv, Python packages, libusb for open3d)
# and then run. Nothing else needs to be set up by hand.
VENV   ?= .venv
PYTHON ?= python3
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.flowkit-installed
DEMO   ?= demo-output

.PHONY: install demo test lint clean-demo

$(STAMP): pyproject.toml scripts/setup.sh
	@VENV=$(VENV) PYTHON=$(PYTHON) bash scripts/setup.sh

install: $(STAMP)

demo: $(STAMP)
	@$(BIN)/python examples/demo.py --out $(DEMO)

test: $(STAMP)
	@$(BIN)/python -m pytest tests -p no:cacheprovider

lint: $(STAMP)
	@$(BIN)/ruff check flowkit tests

clean-demo:
	rm -rf $(DEMO)
