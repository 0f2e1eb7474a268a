# Quick start: `make demo` and `make test`. Each builds its own virtual environment.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
# the Node.js test client of the live view (tests/test_view.py): its packages from the lockfile
NODE_DIR   := tests/node
NODE_STAMP := $(NODE_DIR)/node_modules/.installed

.PHONY: bytecode demo test docs fingerprint bench bench-qp fleet-bench faults dynamic table generalization plots clean

# the node packages are an order-only prerequisite: installed when missing or older than the
# lockfile, without making the Python install out of date
# setup.py builds the one C extension (agentd/control/_planes.c, the plane rows of a tick):
# a change to either installs again, which compiles it again
$(STAMP): pyproject.toml setup.py agentd/control/_planes.c | $(NODE_STAMP)
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev,rotorpy,bench]'
	touch $(STAMP)

# without npm this warns and goes on (the Python install still works; the test that needs
# the client skips and says so), and tries again on the next make
$(NODE_STAMP): $(NODE_DIR)/package-lock.json $(NODE_DIR)/package.json
	@if command -v npm >/dev/null 2>&1; then \
	  echo "npm ci --prefix $(NODE_DIR)" && npm ci --prefix $(NODE_DIR) --no-audit --no-fund --loglevel=error && touch $@; \
	else \
	  echo "warning: npm not found: $(NODE_DIR)/node_modules not installed, so the live-view test of tests/test_view.py will skip" \
	       "(install Node.js and npm, then run: make $(STAMP))" >&2; \
	fi

# Every daemon, vehicle host, router and recorder is a Python process of its own. Where
# PYTHONDONTWRITEBYTECODE is set (it is on the machines this project is built on) Python never caches the project's
# bytecode, and each process compiled all of its modules again: about 0.3 s of CPU per
# process, about 2 CPU-s in every 4-agent launch (7 processes). compileall writes what is out of date.
bytecode: $(STAMP)
	$(BIN)/python -m compileall -q agentd drivers sim

# 4 daemon processes fly formation-4-post on localhost through a Zenoh router, the bus is
# recorded to MCAP, and the replay report (metrics.json, plots) is made from the recording
demo: bytecode
	mkdir -p out/formation-4-post
	$(BIN)/agentd launch deploy/missions/formation-4-post.toml --until-formation --timeout 60 \
	  --record out/formation-4-post/fleet.mcap --report out/formation-4-post/report

# the suite in two parts: first every test that needs no quiet host, on two workers (a
# module stays on one worker, so its fixtures are made once); then, one at a time, the tests
# that fly fleets in real time or load the CPU on purpose (marked alone: tests/conftest.py).
# Both parts always run; make fails if either does.
test: bytecode
	@status=0; \
	$(BIN)/python -m pytest -q -rs --durations=15 -m "not alone" -n 2 --dist loadfile || status=$$?; \
	$(BIN)/python -m pytest -q -rs --durations=15 -m alone || status=$$?; \
	exit $$status

# the documentation site: mkdocs (Material theme) from docs/ into out/site, strict (a warning
# fails the build); the CLI reference page is generated from the argument parser as it builds
docs: $(STAMP)
	NO_MKDOCS_2_WARNING=1 $(BIN)/python -m mkdocs build --strict

# one SHA-256 per batch trial of a fixed set of cases: run on two commits and compare the
# lines (equal lines, bitwise equal trajectories) before calling a refactor behaviour-neutral
fingerprint: bytecode
	$(BIN)/python -m sim.batch.fingerprint

bench: bytecode
	mkdir -p out
	$(BIN)/agentd bench --neighbors 3,9,29 --backend daqp,osqp > out/bench.json
	$(BIN)/agentd bench-link mavlink --quiet
	$(BIN)/agentd bench-link mavsdk --quiet
	$(BIN)/agentd bench-plant --quiet
	$(BIN)/agentd bench-plant --quiet --agents 30

# the QP backends on the controller's own QPs: every shipped mission and 3 generated ones,
# 60 ticks each, captured and solved again by osqp, daqp, proxsuite, piqp (about 3 minutes)
bench-qp: bytecode
	mkdir -p out
	$(BIN)/agentd bench-qp > out/bench-qp.json

# the fault matrix of the README: 2 missions x 6 faults, real daemons (about 2 minutes)
faults: bytecode
	$(BIN)/agentd fault-matrix --out out/faults

# the dynamic-plant table of the README: the post missions with every plant (about 3 minutes)
dynamic: bytecode
	$(BIN)/python -m sim.batch.dynamic_table --out out/dynamic

# the daemon timing figures of the README: 4 daemons at T = 0.1 and 0.02 for 60 s each,
# then 30 daemons at T = 0.1 (about 5 minutes in all)
fleet-bench: bytecode
	$(BIN)/agentd launch deploy/missions/formation-4-post.toml --set controller.T=0.1 --duration 60 --quiet
	$(BIN)/agentd launch deploy/missions/formation-4-post.toml --set controller.T=0.02 --duration 60 --quiet
	$(BIN)/agentd launch deploy/missions/swap-polygon-30-t100.toml --until-formation --timeout 120 --quiet

# table 4.1 of the thesis, 18 cells x 200 trials, in both formulations (about 10 min each on 2 cores)
table: bytecode
	$(BIN)/python -m sim.batch.table41 --trials 200 --jobs 2 --formulation ours --out docs/results
	$(BIN)/python -m sim.batch.table41 --trials 200 --jobs 2 --formulation thesis --out docs/results

# the generalization benchmark: the controller's defaults on generated missions (5 families,
# N = 4..20, kinematic and dynamic plants) next to ORCA on the same geometries (about 35 min on 2 cores)
generalization: bytecode
	$(BIN)/python -m sim.batch.generalization --jobs 2 --out out/generalization

# the committed result plots under docs/
plots: bytecode
	for m in formation-4-post formation-4-post-connectivity bebop-3-anchor swap-polygon-30; do \
	  $(BIN)/agentd sim deploy/missions/$$m.toml --out docs/results/$$m > /dev/null || exit 1; done

clean:
	rm -rf $(VENV) out .pytest_cache $(NODE_DIR)/node_modules
