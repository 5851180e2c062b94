#!/usr/bin/env bash
# PyPI's DOLFINx wheel stack (dolfinx-solver-real, MPICH): venv .venv-wheel from pyenv's
# Python >= 3.12, femreg_fenicsx installed editable (--no-deps). Idempotent.
# Override the interpreter with FEMREG_WHEEL_PYTHON=/path/to/python3.12.
set -euo pipefail
. "$(dirname "${BASH_SOURCE[0]}")/common.sh"
cd "$FEMREG_ROOT"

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
