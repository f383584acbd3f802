# Two commands on a fresh machine with Python 3.11+ and pip: `make demo` and `make test`.
PYTHON ?= python3
VENV ?= .venv
# CPU build of torch; override (e.g. `make test TORCH_VERSION=2.14.1`) to use another.
TORCH_VERSION ?= 2.13.0
# Optional extras of the install (pyproject.toml): `make test EXTRAS=dev,distributed,sim` adds Ray and highway-env (CI does).
EXTRAS ?= dev
# The versions the suite is green with (pip constraints, every extra; torch is pinned by TORCH_VERSION).
# `make test LOCK=` or `make test-latest` installs the newest versions the pyproject.toml ranges allow.
LOCK ?= constraints.txt
PY := $(VENV)/bin/python
comma := ,
STAMP := $(VENV)/.installed-$(subst $(comma),-,$(EXTRAS))$(if $(LOCK),-locked,-latest)
PIP_LOCK := $(if $(LOCK),-c $(LOCK) --build-constraint $(LOCK))
DEMO_OUT ?= runs/demo
LATEST_VENV ?= .venv-latest
ALL_EXTRAS := dev,distributed,bench,sim

.PHONY: install test test-latest lock demo bench reproduce reproduce-quick clutter clutter-quick mutants clean

$(PY):
	$(PYTHON) -m venv $(VENV)

$(STAMP): pyproject.toml $(LOCK) | $(PY)
	rm -f $(VENV)/.installed-*
	$(PY) -m pip install --upgrade pip $(if $(LOCK),-c $(LOCK))
	$(PY) -m pip install "torch==$(TORCH_VERSION)"
	$(PY) -m pip install $(PIP_LOCK) $(if $(LOCK),,--upgrade --upgrade-strategy eager) -e ".[$(EXTRAS)]"
	touch $(STAMP)

install: $(STAMP)

test: install
	$(PY) -m pytest -q

# The suite against the newest releases the ranges allow, in a venv of its own (re-resolved on every call).
test-latest:
	rm -f $(LATEST_VENV)/.installed-*
	$(MAKE) test VENV=$(LATEST_VENV) LOCK=

# Regenerate the lock from a fresh resolve of every extra (then run `make test` and commit it if green).
lock:
	rm -rf .venv-lock
	$(PYTHON) -m venv .venv-lock
	.venv-lock/bin/python -m pip install --upgrade pip setuptools
	.venv-lock/bin/python -m pip install "torch==$(TORCH_VERSION)"
	.venv-lock/bin/python -m pip install -e ".[$(ALL_EXTRAS)]"
	( echo "# pip constraints: the versions \`make test\` is green with (every extra; torch: TORCH_VERSION)."; \
	  echo "# Regenerate with \`make lock\`."; \
	  .venv-lock/bin/python -m pip freeze --all --exclude-editable | grep -viE '^(torch|torch_mppi_cbf)( |=|@)' ) > constraints.txt
	rm -rf .venv-lock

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
