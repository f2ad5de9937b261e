# `make demo` and `make test` bootstrap the virtual environment themselves.
PYTHON ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test bench lint clean docs docs-notebooks browser

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade "pip>=25.1"
	$(BIN)/python -m pip install --quiet -e . --group dev
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/behaviorzoo demo --out out/demo

# Two worker processes, whole test files per worker (module fixtures stay in one process):
# most of the suite's time is single-threaded XLA compilation, so the two cores halve it.
test: $(STAMP) browser
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q -n 2 --dist loadfile

# Benchmarks compare against NumPy, whose OpenBLAS is slowed by these variables on some
# processors; they are unset for the benchmark command alone (never for tests or CI).
bench: $(STAMP)
	env -u OPENBLAS_CORETYPE -u OPENBLAS_L2_SIZE $(BIN)/python benchmarks/planning.py
	env -u OPENBLAS_CORETYPE -u OPENBLAS_L2_SIZE $(BIN)/python benchmarks/gibbs.py
	$(BIN)/python benchmarks/subgoal.py

# The documentation site (Sphinx + myst-nb), warnings as errors. It runs no notebook: the user
# guide shows the executed copies under docs/notebooks/, which `make docs-notebooks` rewrites
# (at toy size; `$(BIN)/python docs/execute_notebooks.py --full` for the default sizes).
docs: $(STAMP)
	$(BIN)/python -m sphinx -b html -W --keep-going -q -d docs/_build/doctrees docs docs/_build/html

docs-notebooks: $(STAMP)
	$(BIN)/python docs/execute_notebooks.py

# tests/test_docs_site.py opens the site in the system's Chromium (Debian package `chromium`),
# never in a browser build downloaded by playwright. Installed here when missing and root.
browser:
	@command -v chromium >/dev/null 2>&1 || { \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium; \
	  else \
	    echo "chromium is missing: install it (sudo apt-get install chromium), or set" \
	      "BEHAVIORZOO_NO_BROWSER=1 to skip the browser test"; \
	  fi; }

lint: $(STAMP)
	$(BIN)/ruff check .

clean:
	rm -rf $(VENV) out build *.egg-info docs/_build docs/_generated
