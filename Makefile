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
demo: $(STAMP)
	$(BIN)/swarm run --scenario forest-b --controller nmpc --mode decentralized --seed 3 $(if $(VIEW),--view $(VIEW))

test: $(PHYSICS)
	$(BIN)/python -m pytest -q

test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow"

mutation: $(STAMP)  # resumable: run it again to go on; docs/testing.md
	$(BIN)/pip install --quiet 'mutmut==3.10.0'
	@# A run killed while it wrote a module's results leaves them empty: that module starts afresh.
	@for m in $$(find mutants -name '*.meta' -empty 2>/dev/null); do rm -f "$$m" "$${m%.meta}" mutants/mutmut-stats.json; done
	@# A module whose source or whose tests changed since its results starts afresh too (kept results would be stale).
	@for m in $$(sed -n 's/^only_mutate = \[\(.*\)\]/\1/p' pyproject.toml | tr -d '",'); do \
		if [ -f "mutants/$$m.meta" ] && [ -n "$$(find "$$m" tests -name '*.py' -newer "mutants/$$m.meta" | head -1)" ]; then \
			echo "mutation: $$m or its tests changed: its mutants run again"; rm -f "mutants/$$m" "mutants/$$m.meta" mutants/mutmut-stats.json; fi; done
	$(BIN)/mutmut run
	$(BIN)/python .ci/mutation-score

bench: $(STAMP)
	$(BIN)/swarm bench solver

multi-host-figures: $(STAMP)  # as root: network namespaces; docs/multi-machine.md
	$(BIN)/python tests/multi_host_figures.py

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache mutants
