# femreg_fenicsx: install and test. The logic lives in scripts/; see README "Install and test".
SHELL := /bin/bash
.DEFAULT_GOAL := help

.PHONY: help setup setup-lint setup-wheel chroot run test test-wheel test-chroot lint ci bench bench-quick clean clean-chroot

help:
	@echo "make run          install what is missing (Debian env), then femreg table1 -o out/table1"
	@echo "make test         Debian env: serial tests, mpirun -n 2 tests, ruff"
	@echo "make test-wheel   PyPI dolfinx-solver-real env (.venv-wheel): serial + mpiexec -n 2"
	@echo "make test-chroot  the other Debian release in an mmdebstrap chroot: serial + mpirun -n 2"
	@echo "make ci           all of the above test targets (bash .ci/run)"
	@echo "make bench        every benchmark, one report: benchmarks/report-<commit>/REPORT.md (hours)"
	@echo "make bench-quick  the same at CI sizes (minutes): benchmarks/report-<commit>-quick/"
	@echo "                  (BENCH_ARGS='--only forward,gradient --resume ...': run_all.py --help)"
	@echo "make clean        remove venvs, out/ and caches (make clean-chroot: the chroot too)"

setup:
	bash scripts/setup-debian.sh

setup-lint:
	bash scripts/setup-debian.sh --lint

setup-wheel:
	bash scripts/setup-wheel.sh

chroot:
	bash scripts/chroot.sh ensure

run: setup
	.venv/bin/femreg table1 -o out/table1 --overwrite

test: setup-lint
	bash scripts/run-tests.sh debian serial mpi lint

lint: setup-lint
	bash scripts/run-tests.sh debian lint

test-wheel: setup-wheel
	bash scripts/run-tests.sh wheel serial mpi

test-chroot: chroot
	bash scripts/run-tests.sh chroot serial mpi

ci:
	bash .ci/run

bench: setup
	PYTHONPATH=. .venv/bin/python benchmarks/run_all.py $(BENCH_ARGS)

bench-quick: setup
	PYTHONPATH=. .venv/bin/python benchmarks/run_all.py --quick $(BENCH_ARGS)

clean:
	rm -rf .venv .venv-wheel out build *.egg-info .pytest_cache .ruff_cache
	find . -name __pycache__ -type d -prune -not -path './.git/*' -exec rm -rf {} +

clean-chroot:
	bash scripts/chroot.sh remove
