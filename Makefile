# Two commands on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
# torch is installed first, pinned, so pip takes the CPU build on this machine's disk
# instead of downloading a CUDA build of several GB; the package metadata keeps a range.
TORCH  := torch==2.13.0
# Material for MkDocs prints a banner about MkDocs 2 on every build; keep the output quiet.
export NO_MKDOCS_2_WARNING := 1

.PHONY: demo test test-slow lint typecheck docs notebooks bench bench-rl bench-mujoco clean

# pip byte-compiles every file it installs on one core (ray, torch, ... about 50 s of a
# fresh install here); it installs them without, and compileall then compiles them on all
# cores (a few third-party files that are not Python 3 fail to compile, as under pip).
# Compiled they must be: with PYTHONDONTWRITEBYTECODE set, as on these machines, every
# process would otherwise compile torch again on import. Not the packages' own test suites
# (pandas/tests, scipy's, sympy's, ...: a fifth of the source), which nothing imports.
PIP     := $(PY) -m pip install -q --no-compile
COMPILE := $(PY) -m compileall -q -j 0 -x '/tests?/' $(VENV)/lib > /dev/null 2>&1 || true
# The dev extra's install runs on one core: the other compiles meanwhile what is already
# there (torch and its dependencies, a third of the source), and COMPILE skips those after.
COMPILE_BESIDE := $(PY) -m compileall -q -x '/tests?/' $(VENV)/lib > /dev/null 2>&1 || true

$(VENV)/.base:
	$(PYTHON) -m venv $(VENV)
	$(PIP) $(TORCH)
	touch $@

$(VENV)/.installed: $(VENV)/.base pyproject.toml
	$(PIP) -e .
	$(COMPILE)
	touch $@

$(VENV)/.installed-dev: $(VENV)/.base pyproject.toml
	$(COMPILE_BESIDE) & compiling=$$!; \
	$(PIP) -e '.[dev]'; installed=$$?; wait $$compiling; [ $$installed -eq 0 ]
	$(COMPILE)
	touch $@ $(VENV)/.installed

$(VENV)/.installed-bench: $(VENV)/.installed-dev
	$(PIP) -e '.[dev,bench]'
	$(COMPILE)
	touch $@

demo: $(VENV)/.installed
	$(VENV)/bin/rlf demo

lint: $(VENV)/.installed-dev
	$(VENV)/bin/ruff check src tests benchmarks notebooks docs

typecheck: $(VENV)/.installed-dev
	$(VENV)/bin/mypy

# pytest executes the notebooks at their small size (tests/test_notebooks.py); the strict
# site build then renders the executed copies they left in build/small/notebooks/, into
# build/site/ (site/ is `make docs`'s, with the notebooks at full size).
# mypy runs beside pytest: the suite leaves part of a core idle while its worker processes
# start (about 30% of its time here), so the type check costs little wall time there.
test: lint
	@mkdir -p build
	$(VENV)/bin/mypy > build/mypy.log 2>&1 & types=$$!; \
	$(PY) -m pytest -q -n 2; tests=$$?; \
	wait $$types; typed=$$?; echo "mypy:"; cat build/mypy.log; \
	[ $$tests -eq 0 ] && [ $$typed -eq 0 ]
	RLF_NOTEBOOK_SIZE=small $(VENV)/bin/mkdocs build --strict -q --site-dir build/site

# The documentation site, into site/ (executes the notebooks whose copy is stale).
docs: $(VENV)/.installed-dev
	$(VENV)/bin/mkdocs build --strict

# Execute the notebooks (stale ones only) into build/notebooks/, with timings.
notebooks: $(VENV)/.installed-dev
	$(PY) notebooks/execute.py

test-slow: $(VENV)/.installed-dev
	$(PY) -m pytest -q -n 2 -m slow

bench: $(VENV)/.installed-bench
	$(PY) benchmarks/mdp_solvers.py

bench-rl: $(VENV)/.installed-bench
	$(PY) benchmarks/reinforce_cartpole.py
	$(PY) benchmarks/vs_sb3.py

# PPO on MuJoCo against SB3 (docs/benchmarks.md): about 20 min, 10 min and 2 h of CPU.
bench-mujoco: $(VENV)/.installed-bench
	cd benchmarks && ../$(PY) mujoco.py throughput --out ../build/mujoco-throughput.json
	cd benchmarks && ../$(PY) mujoco.py pendulums --out ../build/mujoco-pendulums.json
	cd benchmarks && ../$(PY) mujoco.py robot --out ../build/mujoco-robot.json \
		--runs ../build/mujoco-runs

clean:
	rm -rf $(VENV) runs .pytest_cache build site
