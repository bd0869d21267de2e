# Two commands: `make demo` and `make test`. Both create .venv when missing.
PYTHON ?= python3
VENV ?= .venv
TORCH_SPEC ?= torch==2.13.0
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test test-fast lint bench bench-quick install clean

# extras: the tests' tools and Ray (tests/test_batch.py runs the Ray engine; CI installs both through this)
$(STAMP): pyproject.toml scripts/install.sh
	VENV=$(VENV) PYTHON=$(PYTHON) TORCH_SPEC="$(TORCH_SPEC)" EXTRAS=test,ray bash scripts/install.sh
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/opengs-fusion demo

test: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m pytest -q

# Every component once, for real, without the tests over a few seconds (slow) or the headless Chromium ones.
test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not slow and not browser"

lint: $(STAMP)
	$(PY) -m ruff check .

bench: $(STAMP)
	for b in benchmarks/bench_*.py; do OMP_WAIT_POLICY=PASSIVE $(PY) $$b; done

bench-quick: $(STAMP)
	for b in benchmarks/bench_*.py; do OMP_WAIT_POLICY=PASSIVE $(PY) $$b --quick; done

clean:
	rm -rf $(VENV) build *.egg-info
