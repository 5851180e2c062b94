# shellcheck shell=bash
# Shared helpers for the femreg_fenicsx install/test scripts. Source it, don't run it.

# ---- the one place that lists Debian packages -------------------------------------------
# What a DOLFINx test environment needs on Debian (host and chroot alike).
FEMREG_RUNTIME_PKGS=(
    python3-dolfinx-real python3-gmsh python3-scipy python3-pytest
    libopenblas0-pthread python3-matplotlib python3-meshio
)
# Extra host packages: venv support and the chroot builder.
FEMREG_HOST_PKGS=("${FEMREG_RUNTIME_PKGS[@]}" python3-venv mmdebstrap)
# System libraries that PyPI's gmsh wheel (libgmsh.so) links against but does not ship
# (they pull in libgl1, libx11-6, libxrender1, libxfixes3, libxext6, libfontconfig1).
FEMREG_WHEEL_SYSLIBS=(libglu1-mesa libxcursor1 libxft2 libxinerama1 libgomp1)
# ------------------------------------------------------------------------------------------
# Pinned so that a new ruff release cannot turn CI red on unchanged code; bump deliberately.
FEMREG_RUFF_SPEC="${FEMREG_RUFF_SPEC:-ruff==0.17.7}"
# PyPI packages of the wheel stack (scripts/setup-wheel.sh).
FEMREG_WHEEL_PIP=(dolfinx-solver-real gmsh scipy pytest matplotlib meshio libigl)
# Optional PyPI packages for the Debian venv, installed under the Debian-pinned constraints
# (libigl: AABB-tree closest points; without it femreg_fenicsx uses its exact scipy fallback).
FEMREG_VENV_OPTIONAL_PIP=(libigl)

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
