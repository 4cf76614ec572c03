# Quick start: `make run` and `make test` on a fresh clone; each creates .venv on demand.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
SEPA   := $(VENV)/bin/sepa
STAMP  := $(VENV)/.installed

.PHONY: run test bench lint venv clean faults soak

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -e '.[test,lint]'
	touch $(STAMP)

## The main job on the embedded default: the simulated rig, a log written and summarised.
run: $(STAMP)
	$(SEPA) run

## The full test suite.
test: $(STAMP)
	$(PY) -m pytest

## Lint, format check and type check (.ci/run runs it before the tests).
TYPECHECK := build/typecheck
lint: $(STAMP)
	$(VENV)/bin/ruff check daemon drivers tests bench
	$(VENV)/bin/ruff format --check daemon drivers tests bench
	rm -rf $(TYPECHECK) && mkdir -p $(TYPECHECK)/sepa
	cp -rs $(CURDIR)/daemon/. $(TYPECHECK)/sepa/ && ln -sfn $(CURDIR)/drivers $(TYPECHECK)/sepa/drivers
	cd $(TYPECHECK) && $(CURDIR)/$(VENV)/bin/mypy --config-file $(CURDIR)/pyproject.toml -p sepa

## Benchmarks: timing is measured here, never asserted by unit tests. Ends by writing
## docs/PERFORMANCE.md (every goal's figure, its command and its peer, from this run) and
## build/bench.json (all figures). `make bench BENCH_ARGS=--quick` is a smoke test (no doc written).
BENCH_ARGS ?=
bench: $(STAMP)
	$(PY) -m bench --json build/bench.json $(if $(findstring --quick,$(BENCH_ARGS)),,--performance docs/PERFORMANCE.md) $(BENCH_ARGS)

clean:
	rm -rf $(VENV) logs out .pytest_cache build

## The fault matrix: every fault scenario run, docs/RELIABILITY.md written (and the fuzz tests at length).
faults: $(STAMP)
	$(PY) -m bench.faults

## A soak of the service under use: `make soak DURATION=1800`; writes docs/SOAK.md.
DURATION ?= 300
soak: $(STAMP)
	$(PY) -m bench.soak --duration $(DURATION)
