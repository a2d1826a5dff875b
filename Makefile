# The two commands a newcomer needs:  make demo   and   make test
VENV := .venv
BIN := $(VENV)/bin

.PHONY: setup demo test test-all bench clean-demo

$(VENV)/.installed: pyproject.toml tools/setup.sh
	bash tools/setup.sh

setup: $(VENV)/.installed

demo: setup
	$(BIN)/vat demo

test: setup
	$(BIN)/python -m pytest -q

test-all: setup
	VAT_SLOW=1 $(BIN)/python -m pytest -q

clean-demo:
	rm -rf workspaces/demo
