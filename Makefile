# One-command set-up and the main jobs. PY is the project's virtualenv interpreter.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: setup demo test paper docs clean

$(STAMP): pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	# the CPU build of torch 2.13.0 first, so nothing below can pull another build
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[dev,baselines,onnx,gym,sweep,docs,rl]'
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(PY) scripts/train.py

# byte-compiled first: where PYTHONDONTWRITEBYTECODE is set, each of the suite's ~80 script
# runs would otherwise compile the package anew (~0.3 s each)
test: $(STAMP)
	$(PY) -m compileall -q mobile_nn scripts benchmarks tests
	$(PY) -m pytest -q -n 2 tests

paper: $(STAMP)
	$(PY) scripts/train.py experiment=paper

# the documentation site into site/; --strict fails on a broken link or anchor
docs: $(STAMP)
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict

clean:
	rm -rf outputs
