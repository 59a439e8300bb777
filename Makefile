# Two set-up commands for a fresh machine (see README):
#   make demo  - torch-free venv (.venv-demo), base runtime + matplotlib, runs scan completion
#   make test  - full dev venv (.venv), runs the test suite (fast default; slow tests: make test-slow)
PYTHON ?= python3
DEMO_VENV := .venv-demo
DEV_VENV := .venv

.PHONY: demo test test-slow

$(DEMO_VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(DEMO_VENV)
	$(DEMO_VENV)/bin/pip install -q --upgrade pip
	$(DEMO_VENV)/bin/pip install -q -c constraints.txt ".[viz]"
	touch $@

$(DEV_VENV)/.installed: pyproject.toml constraints.txt
	$(PYTHON) -m venv $(DEV_VENV)
	$(DEV_VENV)/bin/pip install -q --upgrade pip
	$(DEV_VENV)/bin/pip install -q -c constraints.txt -e ".[dev]"
	touch $@

demo: $(DEMO_VENV)/.installed
	$(DEMO_VENV)/bin/diffssc demo --out out/demo

test: $(DEV_VENV)/.installed
	$(DEV_VENV)/bin/python -m pytest -q

test-slow: $(DEV_VENV)/.installed
	$(DEV_VENV)/bin/python -m pytest -q -m slow
