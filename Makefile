# Two commands on a fresh machine: `make demo` and `make test`. Both create .venv themselves.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# The optional crazyflow plant (pip extra "physics"): make test installs it, make demo does not.
PHYSICS := $(VENV)/.installed-physics

.PHONY: setup demo test test-fast mutation bench multi-host-figures clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

$(PHYSICS): $(STAMP)
	$(BIN)/pip install --quiet -e '.[dev,physics]'
	touch $(PHYSICS)

setup: $(STAMP)

# `make demo VIEW=web` to watch in a browser (live, file or none as `swarm run --view`)
VIEW ?=
MUTATION_CHILDREN ?= 8
demo: $(STAMP)
	$(BIN)/swarm run --scenario forest-b --controller nmpc --mode decentralized --seed 3 $(if $(VIEW),--view $(VIEW))

test: $(PHYSICS)
	$(BIN)/python -m pytest -q --durations=15  # the 15 slowest tests listed at the end (the suite stays well under 15 min)

test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow"

mutation: $(STAMP)  # resumable: run it again to go on; docs/testing.md
	$(BIN)/pip install --quiet 'mutmut==3.10.0'
	@# A run killed while it wrote a module's results leaves them empty: that module starts afresh.
	@for m in $$(find mutants -name '*.meta' -empty 2>/dev/null); do rm -f "$$m" "$${m%.meta}" mutants/mutmut-stats.json; done
	@# A module just added to only_mutate has a plain copy in mutants/ (copied while it was not mutated) and
	@# no results: mutmut would take the copy as done. (Changed sources and tests mutmut notices itself.)
	@for m in $$($(BIN)/python -c "import tomllib; print(*tomllib.load(open('pyproject.toml', 'rb'))['tool']['mutmut']['only_mutate'])"); do \
		if [ -f "mutants/$$m" ] && [ ! -f "mutants/$$m.meta" ]; then \
			echo "mutation: $$m is new to mutation testing: copied afresh"; rm -f "mutants/$$m" mutants/mutmut-stats.json; fi; done
	@# The bus agent's and the radio bridge's tests mostly wait on the bus: 8 children keep 2 cores busy.
	$(BIN)/mutmut run --max-children $(MUTATION_CHILDREN)
	$(BIN)/python .ci/mutation-score

bench: $(STAMP)
	$(BIN)/swarm bench solver

multi-host-figures: $(STAMP)  # as root: network namespaces; docs/multi-machine.md
	$(BIN)/python tests/multi_host_figures.py

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache mutants
