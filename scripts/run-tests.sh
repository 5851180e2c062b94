#!/usr/bin/env bash
# Run the test suite in one environment (which must already be set up):
#
#   scripts/run-tests.sh ENV [STAGE...]
#     ENV:   debian  Debian's DOLFINx in .venv (/usr/bin/python3 based), Debian's OpenMPI mpirun
#            wheel   PyPI's dolfinx-solver-real in .venv-wheel, the venv's own MPICH mpiexec
#            chroot  the other Debian release in /var/cache/femreg/chroot-SUITE, its own mpirun
#     STAGE: serial  PY -m pytest tests -q, on one pytest-xdist worker per core (at most 4;
#                    --dist loadfile: a test file's module fixtures are built once) with one
#                    BLAS thread per worker; plain pytest when xdist is missing
#            mpi     MPIRUN -n 2 PY -m pytest tests -q -m "not serial" -p no:cacheprovider
#                    with one BLAS thread per rank (OPENBLAS_NUM_THREADS=OMP_NUM_THREADS=1:
#                    Open MPI 5 with --oversubscribe binds no cores, and two OpenBLAS threads
#                    per rank on two cores made one test file 7x slower); --oversubscribe
#                    only when the rank count exceeds the cores
#            lint    ruff check femreg_fenicsx tests scripts notebooks benchmarks (debian
#                    only; skipped with a message when ruff is not installed, a failure
#                    under CI)
#            default: serial mpi (+ lint for debian)
#
# Environment knobs:
#   FEMREG_SLOW=1             also run tests marked slow (the tests read it)
#   FEMREG_NP=2               rank count of the mpi stage
#   FEMREG_TEST_TIMEOUT=2700  seconds per pytest command before it is killed (a hung MPI run)
#   FEMREG_TEST_WORKERS=N     serial-stage workers (default: the cores, at most 4; 1 = no xdist)
#   FEMREG_PHANTOM_NOTEBOOK=0 skip the phantom notebook test (5-15 min; .ci/run sets it for the
#                             wheel and chroot envs)
#   FEMREG_ALLOW_NO_TESTS=1   accept pytest exit 5 ("no tests collected/selected"); by default
#                             it is a failure, so that an empty or fully deselected suite is
#                             never reported as green
#   PYTEST_ADDOPTS            extra pytest options (e.g. "-x -k solver")
# Exit status: 0 when every requested stage passed, else 1 (all stages run regardless).
set -euo pipefail
. "$(dirname "${BASH_SOURCE[0]}")/common.sh"
cd "$FEMREG_ROOT"

ENV_NAME="${1:-}"; shift || true
NP="${FEMREG_NP:-2}"
TIMEOUT="${FEMREG_TEST_TIMEOUT:-2700}"

case "$ENV_NAME" in
    debian)
        PY=("$FEMREG_ROOT/.venv/bin/python")
        [ -x "${PY[0]}" ] || die "no .venv: run scripts/setup-debian.sh (or make test) first"
        launcher=/usr/bin/mpirun.openmpi; [ -x "$launcher" ] || launcher=/usr/bin/mpirun
        MPIRUN=("$launcher")
        # OpenMPI refuses root without this; --oversubscribe (below) lets -n exceed the slots.
        [ "$(id -u)" -ne 0 ] || MPIRUN+=(--allow-run-as-root)
        WRAP=()
        default_stages=(serial mpi lint) ;;
    wheel)
        PY=("$FEMREG_ROOT/.venv-wheel/bin/python")
        [ -x "${PY[0]}" ] || die "no .venv-wheel: run scripts/setup-wheel.sh (or make test-wheel) first"
        MPIRUN=("$FEMREG_ROOT/.venv-wheel/bin/mpiexec")   # MPICH (hydra): no root flags needed
        WRAP=()
        default_stages=(serial mpi) ;;
    chroot)
        # Inside the chroot: its venv on its own /usr/bin/python3 (with libigl, as a user of
        # that release gets from `make`) and its OpenMPI mpirun; the repo is /femreg (cwd) on
        # PYTHONPATH, OMPI_ALLOW_RUN_AS_ROOT* set by chroot.sh.
        PY=("$FEMREG_CHROOT_VENV/bin/python")
        MPIRUN=(mpirun)
        WRAP=("$FEMREG_ROOT/scripts/chroot.sh" run)
        default_stages=(serial mpi) ;;
    *) die "usage: $0 debian|wheel|chroot [serial|mpi|lint ...]" ;;
esac
[ "$#" -gt 0 ] || set -- "${default_stages[@]}"
# Open MPI: --oversubscribe only where it is needed (with it, Open MPI 5 binds no cores).
if [ "$ENV_NAME" != wheel ] && [ "$NP" -gt "$(nproc)" ]; then MPIRUN+=(--oversubscribe); fi
# One BLAS thread per rank (the caller may override).
BLAS_ENV=(env "OPENBLAS_NUM_THREADS=${OPENBLAS_NUM_THREADS:-1}" "OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}")

# Run one command; map pytest's exit 5 (nothing collected/selected) to failure unless allowed.
run_stage() {  # run_stage NAME CMD...
    local name="$1" rc=0 t0=$SECONDS; shift
    log "[$ENV_NAME/$name] $*"
    "$@" || rc=$?
    if [ "$rc" -eq 5 ] && [ "$name" != lint ]; then
        if [ -n "${FEMREG_ALLOW_NO_TESTS:-}" ]; then
            log "[$ENV_NAME/$name] pytest collected/selected no tests (exit 5): accepted (FEMREG_ALLOW_NO_TESTS)"
            rc=0
        else
            log "[$ENV_NAME/$name] pytest collected/selected no tests (exit 5): FAILED"
        fi
    elif [ "$rc" -eq 124 ] || [ "$rc" -eq 137 ]; then
        log "[$ENV_NAME/$name] killed after ${TIMEOUT}s (FEMREG_TEST_TIMEOUT): hung?"
    fi
    if [ "$rc" -eq 0 ]; then
        log "[$ENV_NAME/$name] OK ($((SECONDS - t0)) s)"
    else
        log "[$ENV_NAME/$name] FAILED, exit $rc ($((SECONDS - t0)) s)"
    fi
    return "$rc"
}

# Ctrl-C / TERM: stop after the current command instead of going on to the next stage.
trap 'log "[$ENV_NAME] interrupted"; exit 130' INT
trap 'log "[$ENV_NAME] terminated"; exit 143' TERM

# The serial stage's workers: pytest-xdist, one process per core, each with one BLAS thread.
serial_cmd() {
    local n="${FEMREG_TEST_WORKERS:-}"
    if [ -z "$n" ]; then n="$(nproc)"; [ "$n" -le 4 ] || n=4; fi
    SERIAL=("${PY[@]}" -m pytest tests -q)
    if [ "$n" -gt 1 ]; then
        if "${WRAP[@]}" "${PY[@]}" -c 'import xdist' 2>/dev/null; then
            SERIAL=("${BLAS_ENV[@]}" "${SERIAL[@]}" -n "$n" --dist loadfile)
        else
            log "[$ENV_NAME/serial] pytest-xdist is not installed: one process (the setup script installs it)"
        fi
    fi
}

failed=()
for stage in "$@"; do
    case "$stage" in
        serial)
            serial_cmd
            run_stage serial "${WRAP[@]}" timeout --foreground -k 30 "$TIMEOUT" \
                "${SERIAL[@]}" || failed+=(serial) ;;
        mpi)
            # mpirun/mpiexec exit non-zero when any rank does, so a failure on rank 1 alone fails too.
            run_stage mpi "${WRAP[@]}" timeout --foreground -k 30 "$TIMEOUT" \
                "${BLAS_ENV[@]}" "${MPIRUN[@]}" -n "$NP" "${PY[@]}" -m pytest tests -q -m "not serial" -p no:cacheprovider --color=no \
                || failed+=(mpi) ;;
        lint)
            [ "$ENV_NAME" = debian ] || die "lint runs in the debian env only"
            if [ -x "$FEMREG_ROOT/.venv/bin/ruff" ]; then
                run_stage lint "$FEMREG_ROOT/.venv/bin/ruff" check femreg_fenicsx tests scripts notebooks benchmarks || failed+=(lint)
            elif [ -n "${CI:-}" ]; then
                log "[$ENV_NAME/lint] FAILED: ruff is not installed in .venv (scripts/setup-debian.sh --lint)"
                failed+=(lint)
            else
                log "[$ENV_NAME/lint] skipped: ruff is not installed in .venv (PyPI unreachable?); 'bash scripts/setup-debian.sh --lint' installs it"
            fi ;;
        *) die "unknown stage '$stage' (serial, mpi, lint)" ;;
    esac
done

if [ "${#failed[@]}" -gt 0 ]; then
    log "[$ENV_NAME] FAILED stages: ${failed[*]}"
    exit 1
fi
log "[$ENV_NAME] all stages OK: $*"
