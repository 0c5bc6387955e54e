# Two commands do all set-up: `make demo` and `make test`.
PYTHON ?= python3.11
VENV ?= .venv
PY := $(VENV)/bin/python
# Offline copy of Drake's drake_models package (the Panda); see README.
F3RM_DRAKE_MODELS ?= $(wildcard $(abspath $(CURDIR)/../shared/drake_models))
export F3RM_DRAKE_MODELS

.PHONY: env test demo bench clean

env: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --upgrade pip
	$(PY) -m pip install -e '.[dev]'
	touch $@

test: env
	$(PY) -m pytest -q

demo: env
	$(VENV)/bin/f3rm-drake demo --out runs/demo

bench: env
	$(PY) -m f3rm_drake.bench all

clean:
	rm -rf $(VENV) runs build *.egg-info
