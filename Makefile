# The two commands of the README, plus the long reproductions.
# Every target creates .venv on first use from the pinned requirements.lock.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

# One BLAS thread everywhere (two processes on two cores with default threading ran 30x slower).
export OMP_NUM_THREADS=1
export OPENBLAS_NUM_THREADS=1
export MKL_NUM_THREADS=1

# Pinned kernels, as pipeline/kernels.py sets them (also for pytest and the benchmarks, which
# import numpy before pipeline): numpy's AVX2 loops and OpenBLAS's Haswell kernels on every
# x86-64 CPU with AVX2 and FMA, so the literal runs give the same bytes on AVX-512 and
# AVX2-only machines. `make LWLSPI_PIN_KERNELS=0 ...` turns it off; values already set are kept.
LWLSPI_PIN_KERNELS ?= 1
ifneq ($(LWLSPI_PIN_KERNELS),0)
ifeq ($(shell uname -m),x86_64)
ifndef NPY_ENABLE_CPU_FEATURES
export NPY_DISABLE_CPU_FEATURES ?= X86_V4 AVX512_ICL AVX512_SPR
endif
ifneq ($(shell grep -qw avx2 /proc/cpuinfo && grep -qw fma /proc/cpuinfo && echo yes),)
export OPENBLAS_CORETYPE ?= Haswell
endif
endif
endif
export LWLSPI_PIN_KERNELS

.PHONY: run test test-cluster lint reproduce reproduce-beyond bench clean-venv peers-venv reproduce-peers

$(STAMP): pyproject.toml requirements.lock
	@$(PYTHON) -c 'import sys; v = sys.version_info[:2]; sys.exit(0 if (3, 11) <= v < (3, 14) else "Python 3.11-3.13 is needed, found %d.%d: set PYTHON=python3.12 (for example)" % v)'
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -r requirements.lock
	$(PY) -m pip install -q --no-deps -e .
	@touch $@

run: $(STAMP)
	$(PY) -m pipeline

test: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m pytest -q -m "not slow and not cluster"

# A one-node Slurm cluster on this machine (installed as root on first use), then the sweep and
# the tiny reproduction through launcher=submitit_slurm (tests/test_cluster.py).
test-cluster: $(STAMP)
	scripts/slurm-local.sh start
	$(PY) -m pytest -q -m cluster

lint: $(STAMP)
	$(PY) -m ruff check .

bench: $(STAMP)
	$(PY) benchmarks/bench_fit.py

# The reports' stages on both cores by default; ARGS="launcher=submitit_slurm hydra.launcher.partition=cpu"
# (or any launcher and hydra.launcher.* overrides) runs them elsewhere, with the same reports/.
ARGS ?= launcher=joblib

reproduce: $(STAMP)
	$(PY) -m pipeline.report.reproduce $(ARGS)

reproduce-beyond: $(STAMP)
	$(PY) -m pipeline.report.beyond $(ARGS)

# Deep offline-RL peers (d3rlpy 2.8.1, CPU torch 2.13.0) in a venv of their own: d3rlpy pins
# gymnasium 1.0.0, the lock has 1.4. Run on purpose, never in CI (docs/baselines.md).
PEERS_VENV  := .venv-peers
PEERS_STAMP := $(PEERS_VENV)/.installed

$(PEERS_STAMP): pyproject.toml requirements.lock scripts/peers-venv.sh
	PYTHON=$(PYTHON) VENV=$(PEERS_VENV) scripts/peers-venv.sh

peers-venv: $(PEERS_STAMP)

# LWLSPI, FQI and d3rlpy on the same batches (conf/reproduce/peers.yaml): reports/peers.md
reproduce-peers: $(STAMP) $(PEERS_STAMP)
	$(PY) -m pipeline.report.peers $(ARGS)

clean-venv:
	rm -rf $(VENV)
