# Quick start: `make demo` and `make test`. Each builds its own virtual environment.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test bench table plots clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/agentd sim deploy/missions/formation-4-post.toml --out out/formation-4-post

test: $(STAMP)
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	$(BIN)/agentd bench --neighbors 3
	$(BIN)/agentd bench --neighbors 29

# table 4.1 of the thesis, 18 cells x 200 trials, in both formulations (about 10 min each on 2 cores)
table: $(STAMP)
	$(BIN)/python -m sim.table41 --trials 200 --jobs 2 --formulation ours --out docs/results
	$(BIN)/python -m sim.table41 --trials 200 --jobs 2 --formulation thesis --out docs/results

# the committed result plots under docs/
plots: $(STAMP)
	for m in formation-4-post formation-4-post-connectivity bebop-3-anchor swap-polygon-30; do \
	  $(BIN)/agentd sim deploy/missions/$$m.toml --out docs/results/$$m > /dev/null || exit 1; done

clean:
	rm -rf $(VENV) out .pytest_cache
