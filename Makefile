# Set-up is a stamp target: re-running is fast and changes nothing once the
# environment matches pyproject.toml.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.mvgnerf-installed

.PHONY: demo test setup clean-venv

setup: $(STAMP)

$(STAMP): pyproject.toml scripts/setup_env.sh
	bash scripts/setup_env.sh $(VENV) $(PYTHON)
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/mvgnerf demo

test: $(STAMP)
	$(PY) -m pytest -q

clean-venv:
	rm -rf $(VENV)
