# Single entry point. `make demo` runs the longest chain that exists on the bundled defaults;
# `make test` runs the fast test suite. Both set everything up first (scripts/setup.sh).
VENV   ?= .venv
PY     := $(VENV)/bin/python
PYTEST_ARGS ?=

.PHONY: setup demo test test-all bench bench-full clean

setup:
	@bash scripts/setup.sh

# The longest chain that exists: check the install, simulate hair on the bundled head, make a small
# path-traced synthetic capture (bundled FLAME head + simulated groom), then draw one of its
# ground-truth grooms as strand Gaussians with gaussian_splat. About a minute on 2 cores.
DEMO ?= out/demo
demo: setup
	$(VENV)/bin/physhead-mi doctor
	$(VENV)/bin/physhead-mi simulate scenes/sim/headshake.xml --frames 24 --out $(DEMO)/headshake --overwrite
	$(VENV)/bin/physhead-mi capture scenes/synthetic/default.xml --out $(DEMO)/capture --views 4 --frames 2 --res 128 --spp 16 --static-views 4 --strands 1000 --overwrite
	$(VENV)/bin/physhead-mi render scenes/hair/strands_splat.xml -D strands=$(DEMO)/capture/strands/00001.npz -D res=128 --out $(DEMO)/hair_splat.exr --out $(DEMO)/hair_splat.png
	@echo "demo: outputs under $(DEMO)/ (capture: $(DEMO)/capture/transforms_train.json, images/, bald/, *_masks/)"

# pytest exits 5 when it collected no test: not a failure of the suite itself
test: setup
	@$(PY) -m pytest -m "not slow" -q $(PYTEST_ARGS); rc=$$?; [ $$rc -eq 5 ] && rc=0; exit $$rc

test-all: setup
	@$(PY) -m pytest -q $(PYTEST_ARGS); rc=$$?; [ $$rc -eq 5 ] && rc=0; exit $$rc

# benchmarks print error-vs-time tables; `make bench` runs the small sizes, `make bench-full` the defaults
bench: setup
	@for b in scripts/bench_*.py; do echo "== $$b --quick"; $(PY) $$b --quick || exit 1; done

bench-full: setup
	@for b in scripts/bench_*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

clean:
	rm -rf $(VENV) .cache out
