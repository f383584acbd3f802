# Two commands on a fresh machine with Python 3.11+ and pip: `make demo` and `make test`.
PYTHON ?= python3
VENV ?= .venv
# CPU build of torch; override (e.g. `make test TORCH_VERSION=2.14.1`) to use another.
TORCH_VERSION ?= 2.13.0
# Optional extras of the install (pyproject.toml): `make test EXTRAS=dev,distributed` adds Ray (CI does).
EXTRAS ?= dev
PY := $(VENV)/bin/python
comma := ,
STAMP := $(VENV)/.installed-$(subst $(comma),-,$(EXTRAS))
DEMO_OUT ?= runs/demo

.PHONY: install test demo bench reproduce reproduce-quick clutter clutter-quick mutants clean

$(PY):
	$(PYTHON) -m venv $(VENV)

$(STAMP): pyproject.toml | $(PY)
	$(PY) -m pip install --upgrade pip
	$(PY) -m pip install "torch==$(TORCH_VERSION)"
	$(PY) -m pip install -e ".[$(EXTRAS)]"
	touch $(STAMP)

install: $(STAMP)

test: install
	$(PY) -m pytest -q

demo: install
	$(VENV)/bin/torch-mppi-cbf run --scenario single --controller mppi-cbf \
		--samples 200 --horizon 20 --seeds 0:3 --out $(DEMO_OUT)

bench: install
	$(PY) scripts/bench_solver.py
	$(PY) scripts/bench_solver.py --form paper
	$(PY) scripts/bench_controllers.py

reproduce: install
	$(PY) scripts/reproduce_paper.py --update-readme

reproduce-quick: install
	$(PY) scripts/reproduce_paper.py --quick --out runs/paper-quick

clutter: install
	$(PY) scripts/bench_clutter.py --update-docs

clutter-quick: install
	$(PY) scripts/bench_clutter.py --quick --out runs/clutter-quick

# Mutation testing (docs/mutation.md; [tool.mutmut] in pyproject.toml): slow, not part of `make test`.
# One module: `make mutants MUTANTS='torch_mppi_cbf.costs*'`; survivors: `.venv/bin/mutmut results`.
MUTANTS ?=
MUTANT_JOBS ?= 2
mutants: install
	OMP_NUM_THREADS=1 nice -n 10 $(VENV)/bin/mutmut run --max-children $(MUTANT_JOBS) $(MUTANTS)
	$(VENV)/bin/mutmut results

clean:
	rm -rf $(VENV) *.egg-info mutants
