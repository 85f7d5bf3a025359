# Set-up is automatic: `make demo` and `make test` create .venv (python3 -m venv) and install the
# package with its dev extras when pyproject.toml changed since the last install.
VENV := .venv
PYTHON := $(VENV)/bin/python
STAMP := $(VENV)/.installed

# The main job (one line, easy to change).
DEMO = $(VENV)/bin/ivf app --open-browser

.PHONY: demo test

demo: $(STAMP)
	$(DEMO)

test: $(STAMP)
	$(PYTHON) -m pytest -q

$(PYTHON):
	python3 -m venv $(VENV)

$(STAMP): pyproject.toml | $(PYTHON)
	$(PYTHON) -m pip install -e ".[dev]"
	touch $(STAMP)
