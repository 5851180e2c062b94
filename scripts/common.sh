# shellcheck shell=bash
# Shared helpers for the femreg_fenicsx install/test scripts. Source it, don't run it.

# ---- the one place that lists Debian packages -------------------------------------------
# What a DOLFINx test environment needs on Debian (host and chroot alike).
# python3-venv and python3-setuptools: the venv and an offline (--no-build-isolation)
# editable install of femreg_fenicsx, in the host's .venv and in the chroot's venv alike.
# python3-pytest-xdist: the serial test stage runs on one worker per core (scripts/run-tests.sh).
FEMREG_RUNTIME_PKGS=(
    python3-dolfinx-real python3-gmsh python3-scipy python3-pytest python3-pytest-xdist
    libopenblas0-pthread python3-matplotlib python3-meshio python3-venv python3-setuptools
)
# Host packages of `make run` / `make test` (the chroot builder, mmdebstrap, is installed only
# by scripts/chroot.sh).
FEMREG_HOST_PKGS=("${FEMREG_RUNTIME_PKGS[@]}")
# System libraries that PyPI's gmsh wheel (libgmsh.so) links against but does not ship
# (they pull in libgl1, libx11-6, libxrender1, libxfixes3, libxext6, libfontconfig1).
FEMREG_WHEEL_SYSLIBS=(libglu1-mesa libxcursor1 libxft2 libxinerama1 libgomp1)
# ------------------------------------------------------------------------------------------
# Pinned so that a new ruff release cannot turn CI red on unchanged code; bump deliberately.
FEMREG_RUFF_SPEC="${FEMREG_RUFF_SPEC:-ruff==0.17.7}"
# PyPI packages of the image pipeline (femreg_fenicsx.imaging, .compare): VTK's surface nets
# (multi-label surfaces with shared interfaces), SimpleITK (NIfTI, resampling, Demons,
# B-splines), scikit-image (marching cubes) and nibabel (NIfTI units). Without them the image
# tests skip, saying which package is missing.
FEMREG_IMAGING_PIP=(vtk SimpleITK scikit-image nibabel)
# PyPI packages of the wheel stack (scripts/setup-wheel.sh).
FEMREG_WHEEL_PIP=(dolfinx-solver-real gmsh scipy pytest pytest-xdist matplotlib meshio libigl "${FEMREG_IMAGING_PIP[@]}")
# Optional PyPI packages for the Debian venvs (host and chroot), installed under the
# Debian-pinned constraints (libigl: AABB-tree closest points; without it femreg_fenicsx uses
# its exact scipy fallback). A failure to install one is logged, not fatal.
FEMREG_VENV_OPTIONAL_PIP=(libigl "${FEMREG_IMAGING_PIP[@]}")
# The chroot's venv (inside the chroot): Debian's Python with system site packages + the above.
FEMREG_CHROOT_VENV=/opt/femreg-venv

FEMREG_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
export FEMREG_ROOT

log()  { printf '[femreg] %s\n' "$*" >&2; }
die()  { printf '[femreg] ERROR: %s\n' "$*" >&2; exit 1; }

# Run a command as root: directly if we are root, through sudo if it exists, else fail.
as_root() {
    if [ "$(id -u)" -eq 0 ]; then
        "$@"
    elif command -v sudo >/dev/null 2>&1; then
        sudo "$@"
    else
        die "need root for: $* (not root and no sudo)"
    fi
}

# Print the packages among "$@" that are not fully installed.
missing_debs() {
    local p st
    for p in "$@"; do
        st="$(dpkg-query -W -f='${db:Status-Status}' "$p" 2>/dev/null || true)"
        [ "$st" = installed ] || printf '%s\n' "$p"
    done
}

# Install the missing Debian packages among "$@" (apt-get update once per process first).
apt_install_missing() {
    local missing
    mapfile -t missing < <(missing_debs "$@")
    if [ "${#missing[@]}" -eq 0 ]; then
        log "Debian packages already installed: $*"
        return 0
    fi
    log "installing Debian packages: ${missing[*]}"
    if [ -z "${FEMREG_APT_UPDATED:-}" ]; then
        as_root env DEBIAN_FRONTEND=noninteractive apt-get update -q
        export FEMREG_APT_UPDATED=1
    fi
    as_root env DEBIAN_FRONTEND=noninteractive apt-get install -y -q "${missing[@]}"
}

# Major Debian release of this machine: 12, 13, ...
debian_major() {
    [ -r /etc/debian_version ] || die "not a Debian machine (/etc/debian_version missing)"
    local v
    v="$(cut -d. -f1 /etc/debian_version)"
    case "$v" in
        [0-9]*) printf '%s\n' "$v" ;;
        trixie*) printf '13\n' ;;
        bookworm*) printf '12\n' ;;
        *) die "cannot tell the Debian release from /etc/debian_version: $(cat /etc/debian_version)" ;;
    esac
}

# The *other* Debian release, tested in a chroot.
other_suite() {
    case "$(debian_major)" in
        12) echo trixie ;;
        13) echo bookworm ;;
        *) die "no chroot suite defined for Debian $(debian_major) (supported hosts: 12, 13)" ;;
    esac
}

FEMREG_CHROOT_BASE="${FEMREG_CHROOT_BASE:-/var/cache/femreg}"
chroot_dir() { printf '%s/chroot-%s\n' "$FEMREG_CHROOT_BASE" "${1:-$(other_suite)}"; }

# ---- Debian venvs ------------------------------------------------------------------------
# (Re)create VENV from /usr/bin/python3 with --system-site-packages unless it already is one,
# and write VENV/constraints.txt: every Python distribution Debian installed, pinned to
# Debian's version, so that no pip install into VENV replaces the ABI-bound numpy, mpi4py,
# petsc4py or scipy.
debian_venv() {  # debian_venv VENV
    local venv="$1" vpy="$1/bin/python"
    if [ -x "$vpy" ] && grep -qx 'include-system-site-packages = true' "$venv/pyvenv.cfg" \
       && grep -qx 'home = /usr/bin' "$venv/pyvenv.cfg" && "$vpy" -c 'import dolfinx' 2>/dev/null; then
        :
    else
        log "creating $venv from /usr/bin/python3 (--system-site-packages)"
        rm -rf "$venv"
        /usr/bin/python3 -m venv --system-site-packages "$venv"
    fi
    "$vpy" "$FEMREG_ROOT/scripts/debian_pins.py" "$venv/constraints.txt"
}

# pip install each of "$@" into VENV under its Debian pins; log (not fail) what does not
# install, and return 1 if anything did not (so that the caller does not stamp the setup as
# complete and retries next time). Short timeouts: an unreachable PyPI must not stall `make run`.
venv_pip_optional() {  # venv_pip_optional VENV PKG...
    local venv="$1" pkg rc=0; shift
    for pkg in "$@"; do
        if ! "$venv/bin/python" -m pip install -q --retries 1 --timeout 30 \
                -c "$venv/constraints.txt" "$pkg"; then
            log "optional $pkg not installable under Debian's pins (or PyPI unreachable): using the fallback"
            rc=1
        fi
    done
    return "$rc"
}
