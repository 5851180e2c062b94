#!/usr/bin/env bash
# Debian's own DOLFINx stack: apt packages + a venv (.venv) on /usr/bin/python3 that sees
# Debian's numpy/mpi4py/petsc4py/dolfinx (--system-site-packages), with femreg_fenicsx
# installed editable and ruff. pip is never allowed to replace a Debian package in it.
# Idempotent: a second run with nothing changed takes about a second.
set -euo pipefail
. "$(dirname "${BASH_SOURCE[0]}")/common.sh"
cd "$FEMREG_ROOT"

apt_install_missing "${FEMREG_HOST_PKGS[@]}"

SYSPY=/usr/bin/python3
VENV="$FEMREG_ROOT/.venv"
VPY="$VENV/bin/python"
[ -x "$SYSPY" ] || die "$SYSPY missing after installing Debian's packages"

# (Re)create the venv if it is missing or was not made from Debian's python with system site packages.
if [ -x "$VPY" ] && grep -qx 'include-system-site-packages = true' "$VENV/pyvenv.cfg" \
   && grep -qx 'home = /usr/bin' "$VENV/pyvenv.cfg" && "$VPY" -c 'import dolfinx' 2>/dev/null; then
    :
else
    log "creating $VENV from $SYSPY (--system-site-packages)"
    rm -rf "$VENV"
    "$SYSPY" -m venv --system-site-packages "$VENV"
fi

# Skip pip when nothing it depends on changed since the last successful run.
stamp_now="$( { cat pyproject.toml; dpkg-query -W "${FEMREG_HOST_PKGS[@]}"; "$VPY" -V; echo "$FEMREG_RUFF_SPEC" "${FEMREG_VENV_OPTIONAL_PIP[*]}"; } | sha256sum | cut -d' ' -f1)"
STAMP="$VENV/.femreg-setup-stamp"
if [ -f "$STAMP" ] && [ "$(cat "$STAMP")" = "$stamp_now" ] && [ -x "$VENV/bin/ruff" ] \
   && "$VPY" -c 'import femreg_fenicsx' 2>/dev/null; then
    log "Debian venv up to date ($VENV)"
else
    # Constraints: every distribution Debian installed, pinned to Debian's version, so that no pip
    # install into this venv can pull a newer numpy/scipy/mpi4py/petsc4py over Debian's ABI-bound ones.
    CONSTRAINTS="$VENV/constraints.txt"
    "$VPY" - "$CONSTRAINTS" <<'PY'
import sys, importlib.metadata as md
from pip._vendor.packaging.version import Version, InvalidVersion
from pip._vendor.packaging.utils import canonicalize_name
skip = {"pip", "setuptools", "wheel", "femreg-fenicsx"}
pins = {}
for d in md.distributions():
    loc = str(d.locate_file(""))
    if loc.startswith(sys.prefix) or not loc.startswith("/usr/"):  # Debian's site-packages only
        continue
    name, ver = d.metadata["Name"], d.version
    if not name or canonicalize_name(name) in skip:
        continue
    try:
        Version(ver)
    except InvalidVersion:
        continue
    pins.setdefault(canonicalize_name(name), ver)
with open(sys.argv[1], "w") as f:
    f.write("# written by scripts/setup-debian.sh from the Python packages Debian installed\n")
    for n in sorted(pins):
        f.write(f"{n}=={pins[n]}\n")
print(f"[femreg] {len(pins)} Debian packages pinned in {sys.argv[1]}", file=sys.stderr)
PY
    log "pip: femreg_fenicsx (editable, --no-deps) and ruff into $VENV"
    "$VPY" -m pip install -q -c "$CONSTRAINTS" --no-deps -e .
    "$VPY" -m pip install -q -c "$CONSTRAINTS" "$FEMREG_RUFF_SPEC"
    for pkg in "${FEMREG_VENV_OPTIONAL_PIP[@]}"; do
        "$VPY" -m pip install -q -c "$CONSTRAINTS" "$pkg" \
            || log "optional $pkg not installable under Debian's pins: using the fallback"
    done
    printf '%s\n' "$stamp_now" > "$STAMP"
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
