# Single entry point. `make demo` runs the longest chain that exists on the bundled defaults;
# `make test` runs the fast test suite. Both set everything up first (scripts/setup.sh).
VENV   ?= .venv
PY     := $(VENV)/bin/python
PYTEST_ARGS ?=

.PHONY: setup demo test test-all bench clean

setup:
	@bash scripts/setup.sh

demo: setup
	$(VENV)/bin/physhead-mi doctor
	$(VENV)/bin/physhead-mi render scenes/basic/spheres.xml -D res=128 --out out/demo/spheres.exr --out out/demo/spheres.png

# pytest exits 5 when it collected no test: not a failure of the suite itself
test: setup
	@$(PY) -m pytest -m "not slow" -q $(PYTEST_ARGS); rc=$$?; [ $$rc -eq 5 ] && rc=0; exit $$rc

test-all: setup
	@$(PY) -m pytest -q $(PYTEST_ARGS); rc=$$?; [ $$rc -eq 5 ] && rc=0; exit $$rc

bench: setup
	@for b in scripts/bench_*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

clean:
	rm -rf $(VENV) .cache out
