#!/usr/bin/env bash
# PyPI's DOLFINx wheel stack (dolfinx-solver-real, MPICH): venv .venv-wheel from pyenv's
# Python >= 3.12, femreg_fenicsx installed editable (--no-deps). Idempotent.
# Override the interpreter with FEMREG_WHEEL_PYTHON=/path/to/python3.12.
#
# Opt-in: --adjoint also installs dolfinx-adjoint and its pure-Python dependencies for
# benchmarks/bench_adjoint.py (nothing else, neither the tests nor the default setup, uses
# them). Each goes in with --no-deps: dolfinx-adjoint and fenicsx-compat require the
# distribution "fenics-dolfinx", which the wheel stack provides as dolfinx-solver-real, so
# pip's resolver would otherwise pull a second DOLFINx (and numpy/petsc4py/mpi4py) over it.
set -euo pipefail
. "$(dirname "${BASH_SOURCE[0]}")/common.sh"
cd "$FEMREG_ROOT"

WITH_ADJOINT=0
for arg in "$@"; do
    case "$arg" in
        --adjoint) WITH_ADJOINT=1 ;;
        -h|--help) sed -n '2,9p' "${BASH_SOURCE[0]}"; exit 0 ;;
        *) die "unknown option $arg (expected --adjoint)" ;;
    esac
done
# dolfinx-adjoint 0.4 needs: pyadjoint-ad (-> checkpoint_schedules, scipy, sympy -> mpmath),
# fenicsx-compat, packaging, h5py; scipy, numpy and packaging are in the stack already.
ADJOINT_PIP=(dolfinx-adjoint==0.4.0 pyadjoint-ad==2026.10.0 fenicsx-compat==0.4.0
             checkpoint_schedules==1.0.4 sympy==1.14.0 mpmath==1.3.0 h5py==3.16.0)

VENV="$FEMREG_ROOT/.venv-wheel"
VPY="$VENV/bin/python"

# Pick the base interpreter: FEMREG_WHEEL_PYTHON, else pyenv's lowest CPython >= 3.12.
find_python() {
    if [ -n "${FEMREG_WHEEL_PYTHON:-}" ]; then
        printf '%s\n' "$FEMREG_WHEEL_PYTHON"; return
    fi
    local root=""
    if command -v pyenv >/dev/null 2>&1; then root="$(pyenv root)"; fi
    [ -n "$root" ] || root="${PYENV_ROOT:-$HOME/.pyenv}"
    local best="" bestv="" py v
    for py in "$root"/versions/[0-9]*.[0-9]*.[0-9]*/bin/python3; do
        [ -x "$py" ] || continue
        v="$("$py" -c 'import sys; ok = sys.version_info >= (3, 12) and sys.implementation.name == "cpython"; print("%d.%03d.%03d" % sys.version_info[:3] if ok else "no")' 2>/dev/null)" || continue
        [ -n "$v" ] && [ "$v" != no ] || continue
        if [ -z "$bestv" ] || [[ "$v" < "$bestv" ]]; then best="$py"; bestv="$v"; fi
    done
    printf '%s\n' "$best"
}
BASEPY="$(find_python)"
[ -n "$BASEPY" ] && [ -x "$BASEPY" ] || die "no Python >= 3.12 found for the wheel env: pyenv versions offers none (install one with 'pyenv install 3.12', or set FEMREG_WHEEL_PYTHON)"
"$BASEPY" -c 'import sys; assert sys.version_info >= (3, 12), sys.version' \
    || die "$BASEPY is older than Python 3.12"

# (Re)create the venv if missing, broken, or made from another interpreter.
BASEVER="$("$BASEPY" -c 'import sys; print(sys.version.split()[0])')"
if ! { [ -x "$VPY" ] && [ "$("$VPY" -c 'import sys; print(sys.version.split()[0])' 2>/dev/null)" = "$BASEVER" ]; }; then
    log "creating $VENV from $BASEPY (Python $BASEVER)"
    rm -rf "$VENV"
    "$BASEPY" -m venv "$VENV"
fi

stamp_now="$( { cat pyproject.toml; echo "${FEMREG_WHEEL_PIP[*]}"; "$VPY" -V; } | sha256sum | cut -d' ' -f1)"
STAMP="$VENV/.femreg-setup-stamp"
if [ -f "$STAMP" ] && [ "$(cat "$STAMP")" = "$stamp_now" ] && "$VPY" -c 'import femreg_fenicsx' 2>/dev/null; then
    log "wheel venv up to date ($VENV)"
else
    log "pip: ${FEMREG_WHEEL_PIP[*]} into $VENV"
    "$VPY" -m pip install -q --upgrade pip
    "$VPY" -m pip install -q "${FEMREG_WHEEL_PIP[@]}"
    "$VPY" -m pip install -q --no-deps -e .
    printf '%s\n' "$stamp_now" > "$STAMP"
fi

# PyPI's gmsh wheel links against X/GL libraries it does not ship (a fresh Debian image lacks
# them; Debian's python3-gmsh happens to pull them in). Install what is missing, then check.
apt_install_missing "${FEMREG_WHEEL_SYSLIBS[@]}"
"$VPY" -c 'import gmsh' || die "gmsh from PyPI does not import in $VENV (missing system library?)"

# Sanity: the wheel's stack and its own MPI launcher.
[ -x "$VENV/bin/mpiexec" ] || die "$VENV/bin/mpiexec missing (the wheel's MPICH should provide it)"
"$VPY" - <<'PY'
import sys
import dolfinx_solver  # noqa: F401  (must precede dolfinx/petsc4py for the wheel)
import dolfinx, gmsh, mpi4py, petsc4py
print(f"[femreg] wheel env: Python {sys.version.split()[0]}, dolfinx {dolfinx.__version__}, "
      f"petsc4py {petsc4py.__version__}, mpi4py {mpi4py.__version__}, gmsh {gmsh.__version__}",
      file=sys.stderr)
PY

if [ "$WITH_ADJOINT" = 1 ]; then
    log "pip --no-deps: ${ADJOINT_PIP[*]} into $VENV (for benchmarks/bench_adjoint.py)"
    "$VPY" -m pip install -q --no-deps "${ADJOINT_PIP[@]}"
    "$VPY" - <<'PY' || die "dolfinx-adjoint does not import in the wheel env"
import sys
import femreg_fenicsx  # noqa: F401  (imports dolfinx_solver first)
import dolfinx_adjoint, pyadjoint, checkpoint_schedules, fenicsx_compat, sympy, h5py  # noqa
import dolfinx, numpy
print(f"[femreg] dolfinx-adjoint {dolfinx_adjoint.__version__} on dolfinx {dolfinx.__version__}, "
      f"numpy {numpy.__version__}", file=sys.stderr)
PY
fi
