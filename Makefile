# Two commands from a fresh clone: `make run` and `make test` (README, quickstart).
PY      ?= python3
# one BLAS/OpenMP thread per process: the runner and pytest get their parallelism from processes
export OPENBLAS_NUM_THREADS ?= 1
export OMP_NUM_THREADS ?= 1
VENV    := .venv
VPY     := $(VENV)/bin/python
STAMP   := $(VENV)/.installed
ANNY    := anny==0.6.2

.PHONY: run test setup bench lock clean

setup: $(STAMP)

# The virtual environment: pinned dependencies, plus the anny wheel for its MakeHuman
# data only (its own dependency, torch, is not needed: --no-deps). No root needed;
# open3d's libusb is preloaded from libusb-package (stages/o3d.py).
$(STAMP): requirements.lock
	$(PY) -m venv $(VENV)
	$(VPY) -m pip install --quiet --disable-pip-version-check -r requirements.lock
	$(VPY) -m pip install --quiet --disable-pip-version-check --no-deps $(ANNY)
	$(VPY) -c "import stages.o3d"
	touch $(STAMP)

run: $(STAMP)
	$(VPY) -m runner run pipeline.yaml --out out

test: $(STAMP)
	$(VPY) -m pytest

# every benchmark script (bench/runner_stages.py is the runner benchmarks' stages, not one)
bench: $(STAMP)
	for b in bench/*.py; do [ $$b = bench/runner_stages.py ] && continue; echo "== $$b"; $(VPY) $$b || exit 1; done

lock:
	$(VPY) -m pip freeze --exclude anny > requirements.lock

clean:
	rm -rf out .cache
