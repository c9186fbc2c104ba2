# aocompanion: `make reproduce` regenerates every figure of the headline preset (medium, from
# the shipped weights, once they are shipped; until then quick, end to end); `make
# reproduce-quick` retrains everything on the quick preset; `make test` runs the whole suite,
# notebooks included (smoke preset); `make lab` opens JupyterLab in the project's environment.
# All build .venv from environment.lock first when it is missing or older than the lock.

PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.aoc-installed

export MPLBACKEND := Agg
# torch's two intra-op threads spin against each other when the machine is shared
# (notebook kernels beside pytest); the suite's tensors are small enough for one.
export OMP_NUM_THREADS ?= 1
# The tests that do run two threads (batch invariance) sleep instead of spinning while they wait
# for each other: beside another busy process, spinning ran one such test 56-80 s, sleeping 36 s.
# Scheduling only: the work's split between threads, and so every bit, is the same.
export OMP_WAIT_POLICY ?= PASSIVE

.PHONY: test test-layers test-unit test-notebooks reproduce reproduce-quick lab bench docs clean-venv

# The lock pins every package the project needs, so they install without resolving (--no-deps),
# in LOCK_JOBS pip processes at once, each a disjoint slice of the lock: one pip works serially
# (index queries, downloads, unpacking, byte-compiling), 175-192 s on a 2-core EPYC where four
# took 97 s. `pip check` then verifies that the set is complete and consistent.
LOCK_JOBS ?= 4
PIP = $(BIN)/python -m pip --disable-pip-version-check
$(STAMP): environment.lock pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	@rm -rf $(VENV)/lock-slices && mkdir $(VENV)/lock-slices && \
	  grep '==' environment.lock | split -n r/$(LOCK_JOBS) - $(VENV)/lock-slices/slice-
	@echo "pip install --no-deps -r environment.lock ($(LOCK_JOBS) slices at once)"
	@pids=; for f in $(VENV)/lock-slices/slice-*; do \
	  $(PIP) install --quiet --no-deps -r $$f & pids="$$pids $$!"; done; \
	  rc=0; for p in $$pids; do wait $$p || rc=1; done; exit $$rc
	$(PIP) check
	$(PIP) install --quiet --no-deps -e .
	@rm -rf $(VENV)/lock-slices
	@touch $(STAMP)

# The unit stage (TEST_JOBS workers) and the notebooks' chain (set-up, figures, claims; one
# kernel at a time) run side by side: one after the other, a core idled while the set-up and
# claims notebooks ran (one kernel each, in order) and while the unit stage's last worker
# finished. On a 2-core EPYC 25/1, side by side in one sitting: 10 min 26 s one after the other,
# 9 min 45 s beside it with the figures on two workers (four busy processes), 9 min 11 s and
# 9 min 52 s (two runs) with them on one (CHANGELOG). Each stage's output is printed whole
# when it ends (--output-sync).
test: test-layers
	@$(MAKE) --no-print-directory --output-sync=target -j2 test-unit test-notebooks NB_JOBS=1

# the package's layering (pyproject.toml's [tool.importlinter] contracts; docs/design.md)
test-layers: $(STAMP)
	$(BIN)/lint-imports

# CI has two cores and every test runs on one thread, so the suite runs on TEST_JOBS pytest-xdist
# workers (in one pytest process CI took 2 610 s of its 90 minutes on a 2-core part; make TEST_JOBS=0 runs
# it in one process). --dist loadfile keeps a file's tests, and so its module fixtures, on one worker;
# --no-loadscope-reorder keeps the collection order (tests/conftest.py: slow files first) where
# xdist would hand out the files with the most tests first and a one-test 8-minute file last.
TEST_JOBS ?= 2
XDIST = $(if $(filter-out 0,$(TEST_JOBS)),-n $(TEST_JOBS) --dist loadfile --no-loadscope-reorder)
# the figure notebooks' workers (make test-notebooks alone: TEST_JOBS; make test: one, beside the unit stage)
NB_JOBS ?= $(TEST_JOBS)
NB_XDIST = $(if $(filter-out 0 1,$(NB_JOBS)),-n $(NB_JOBS) --dist loadfile --no-loadscope-reorder)
# The notebooks run their simulator kernels eagerly (AOC_COMPILE=0): each notebook is a fresh
# kernel that would spend ~25 s tracing and compiling for seconds of smoke-sized work (0*: 103 s
# compiled, 77 s eager). The compiled kernels, and their agreement with the eager functions, are
# the unit stage's subject.
NBVAL = AOC_PRESET=smoke AOC_COMPILE=0 $(BIN)/python -m pytest --nbval-lax -p no:cacheprovider

test-unit: $(STAMP)
	$(BIN)/python -m pytest -p no:nbval $(XDIST) --durations=15 --ignore=tests/site tests

# the notebooks in aoc reproduce's stages: the set-up ones (0*) in order, as each feeds the next;
# the figures (1*, 2*) TEST_JOBS at once, each notebook's cells in one kernel on one worker; the
# claims (9*), which read every figure's results, last
# The figures go out longest first (smoke, measured on an EPYC), so that the last one a worker
# takes is short; a notebook not named here follows them.
LONGEST_FIRST := $(wildcard $(foreach n,19 17 14 18 13 20 16 15 10,notebooks/$(n)_*.ipynb))
FIGURE_NOTEBOOKS = $(LONGEST_FIRST) $(filter-out $(LONGEST_FIRST),$(sort $(wildcard notebooks/[1-8]*.ipynb)))
test-notebooks: $(STAMP)
	$(NBVAL) notebooks/0*.ipynb
	$(NBVAL) $(NB_XDIST) $(FIGURE_NOTEBOOKS)
	$(NBVAL) notebooks/9*.ipynb

reproduce: $(STAMP)
	$(BIN)/aoc reproduce --preset auto --jobs 2

reproduce-quick: $(STAMP)
	$(BIN)/aoc reproduce --preset quick --jobs 2

# the notebooks find the project through aocompanion.artefacts.paths, whatever directory Lab starts in
lab: $(STAMP)
	$(BIN)/jupyter lab --notebook-dir=notebooks

bench: $(STAMP)
	$(BIN)/aoc bench sim --json

# The companion site: MkDocs with mkdocs-jupyter over the README, docs/, the results and the
# executed notebooks (tools/build_site.py), into build/site; then a real headless browser
# (Debian's Chromium, through Selenium and Debian's ChromeDriver) opens every page, checks its
# figures load and its links resolve, and saves the landing page's screenshot as
# docs/site_landing.png. The site's tools are pinned in docs.lock, apart from the test environment.
DOCS_STAMP := $(VENV)/.aoc-docs-installed
$(DOCS_STAMP): docs.lock $(STAMP)
	$(PIP) install --quiet --no-deps -r docs.lock
	$(PIP) check
	@touch $@

docs: $(DOCS_STAMP)
	NO_MKDOCS_2_WARNING=1 $(BIN)/python tools/build_site.py
	@command -v chromium >/dev/null && command -v chromedriver >/dev/null || { echo "make docs: the browser test \
	  needs Debian's chromium and chromium-driver (apt-get install chromium chromium-driver)" >&2; exit 2; }
	$(BIN)/python -m pytest -p no:cacheprovider -p no:nbval -q tests/site

clean-venv:
	rm -rf $(VENV)
