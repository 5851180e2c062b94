#!/usr/bin/env bash
# Debian's own DOLFINx stack: apt packages + a venv (.venv) on /usr/bin/python3 that sees
# Debian's numpy/mpi4py/petsc4py/dolfinx (--system-site-packages), with femreg_fenicsx
# installed editable. pip is never allowed to replace a Debian package in it.
#
#   scripts/setup-debian.sh          what `make run` needs: apt only (the editable install is
#                                    offline: --no-build-isolation with Debian's setuptools);
#                                    libigl from PyPI if reachable (else the scipy fallback)
#   scripts/setup-debian.sh --lint   also ruff from PyPI (for `make test`'s lint stage)
#
# Idempotent: a second run with nothing changed takes about a second.
set -euo pipefail
. "$(dirname "${BASH_SOURCE[0]}")/common.sh"
cd "$FEMREG_ROOT"

WITH_LINT=
case "${1:-}" in
    "") ;;
    --lint) WITH_LINT=1 ;;
    *) die "usage: $0 [--lint]" ;;
esac

apt_install_missing "${FEMREG_HOST_PKGS[@]}"
[ -x /usr/bin/python3 ] || die "/usr/bin/python3 missing after installing Debian's packages"

VENV="$FEMREG_ROOT/.venv"
VPY="$VENV/bin/python"

# Skip pip when nothing it depends on changed since the last successful run.
stamp_now="$( { cat pyproject.toml; dpkg-query -W "${FEMREG_HOST_PKGS[@]}"; /usr/bin/python3 -V; echo "${FEMREG_VENV_OPTIONAL_PIP[*]}"; } | sha256sum | cut -d' ' -f1)"
STAMP="$VENV/.femreg-setup-stamp"
if [ -f "$STAMP" ] && [ "$(cat "$STAMP")" = "$stamp_now" ] && [ -x "$VPY" ] \
   && "$VPY" -c 'import femreg_fenicsx' 2>/dev/null; then
    log "Debian venv up to date ($VENV)"
else
    debian_venv "$VENV"
    log "pip: femreg_fenicsx (editable, --no-deps, offline) into $VENV"
    "$VPY" -m pip install -q -c "$VENV/constraints.txt" --no-deps --no-build-isolation -e .
    if venv_pip_optional "$VENV" "${FEMREG_VENV_OPTIONAL_PIP[@]}"; then
        printf '%s\n' "$stamp_now" > "$STAMP"
    fi
fi
if [ -n "$WITH_LINT" ] && ! "$VENV/bin/ruff" --version 2>/dev/null | grep -qx "ruff ${FEMREG_RUFF_SPEC#ruff==}"; then
    log "pip: $FEMREG_RUFF_SPEC into $VENV (lint)"
    "$VPY" -m pip install -q --retries 1 --timeout 30 -c "$VENV/constraints.txt" "$FEMREG_RUFF_SPEC" \
        || log "could not install $FEMREG_RUFF_SPEC (PyPI unreachable?): the lint stage will say so"
fi

# Sanity: the venv must use Debian's compiled stack, not a pip copy.
"$VPY" - <<'PY'
import sys, numpy, mpi4py, petsc4py, dolfinx
for m in (numpy, mpi4py, petsc4py, dolfinx):
    if m.__file__.startswith(sys.prefix) or not m.__file__.startswith("/usr/"):
        raise SystemExit(f"[femreg] ERROR: {m.__name__} comes from {m.__file__}, not Debian")
print(f"[femreg] Debian env: dolfinx {dolfinx.__version__}, numpy {numpy.__version__}, "
      f"mpi4py {mpi4py.__version__}, petsc4py {petsc4py.__version__}", file=sys.stderr)
PY
