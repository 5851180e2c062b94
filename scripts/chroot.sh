#!/usr/bin/env bash
# The *other* Debian release's DOLFINx stack, in an mmdebstrap chroot
# (on Debian 12: trixie / DOLFINx 0.9; on Debian 13: bookworm / DOLFINx 0.5).
#
#   scripts/chroot.sh ensure            build the chroot, or reuse it when it is complete
#   scripts/chroot.sh run CMD [ARG...]  run CMD in it, the repo bind-mounted at /femreg (cwd)
#   scripts/chroot.sh shell             interactive shell in it (same mounts)
#   scripts/chroot.sh path              print the chroot directory
#   scripts/chroot.sh remove            delete the chroot
#
# The chroot lives at /var/cache/femreg/chroot-SUITE (FEMREG_CHROOT_BASE overrides the folder).
# "Complete" means DIR/.femreg-stamp exists and holds the current suite + package list; it is
# written only after a successful build, so a failed or interrupted build, or a changed package
# list, is rebuilt. A chroot made by hand (no stamp) is adopted if its dpkg state is sane: the
# missing packages are installed into it with apt, then it is verified and stamped.
#
# `run` bind-mounts the repo, /proc, /sys, /dev and /dev/shm (OpenMPI needs them). It does so in
# a private mount namespace (unshare) where available, so the mounts vanish with the process
# even if it is killed; a trap unmounts them as well (on exit, error, Ctrl-C, TERM).
set -euo pipefail
. "$(dirname "${BASH_SOURCE[0]}")/common.sh"

SUITE="${FEMREG_CHROOT_SUITE:-$(other_suite)}"
DIR="$(chroot_dir "$SUITE")"
STAMP="$DIR/.femreg-stamp"
LOCK="$FEMREG_CHROOT_BASE/chroot-$SUITE.lock"
SELF="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)/$(basename "${BASH_SOURCE[0]}")"

stamp_text() {
    printf 'suite=%s\nvariant=apt\npackages=%s\nvenv=%s optional=%s\n' "$SUITE" \
        "$(IFS=,; echo "${FEMREG_RUNTIME_PKGS[*]}")" "$FEMREG_CHROOT_VENV" "${FEMREG_VENV_OPTIONAL_PIP[*]}"
}

need_root() {
    [ "$(id -u)" -eq 0 ] && return 0
    command -v sudo >/dev/null 2>&1 || die "the chroot needs root (not root and no sudo)"
    exec sudo --preserve-env "$SELF" "$@"
}

take_lock() {  # take_lock -s|-x : shared for using the chroot, exclusive for building it
    mkdir -p "$FEMREG_CHROOT_BASE"
    exec 9>"$LOCK"
    if ! flock -n "$1" 9; then
        log "waiting for another femreg process using $DIR ($LOCK)"
        flock "$1" 9
    fi
}

mounts_under() { awk -v d="$1" '$2 == d || index($2, d "/") == 1 {print $2}' /proc/mounts; }

# A build started outside these scripts (e.g. by hand) may still be writing DIR: wait for it.
wait_foreign_build() {
    local waited=0
    while pgrep -f "mmdebstrap.* $DIR( |$)" >/dev/null 2>&1; do
        [ "$waited" -eq 0 ] && log "an mmdebstrap into $DIR is running; waiting for it to finish"
        sleep 5; waited=$((waited + 5))
        [ "$waited" -lt 1800 ] || die "mmdebstrap into $DIR still running after 30 min"
    done
}

# ---- mounts ------------------------------------------------------------------------------
MOUNTED=()
undo_mounts() {
    local i m
    for ((i = ${#MOUNTED[@]} - 1; i >= 0; i--)); do
        m="${MOUNTED[$i]}"
        umount "$m" 2>/dev/null || umount -l "$m" 2>/dev/null || log "WARNING: could not unmount $m"
    done
    MOUNTED=()
}
do_mount() {  # do_mount SRC DEST
    mkdir -p "$2"
    mount --bind "$1" "$2"
    MOUNTED+=("$2")
}
setup_mounts() {
    trap 'undo_mounts' EXIT
    trap 'undo_mounts; exit 130' INT
    trap 'undo_mounts; exit 143' TERM
    trap 'undo_mounts; exit 129' HUP
    [ -z "$(mounts_under "$DIR")" ] || [ -n "${FEMREG_IN_MNTNS:-}" ] \
        || log "WARNING: mounts already present under $DIR: $(mounts_under "$DIR" | tr '\n' ' ')"
    do_mount /proc "$DIR/proc"
    do_mount /sys "$DIR/sys"
    do_mount /dev "$DIR/dev"
    do_mount /dev/shm "$DIR/dev/shm"
    do_mount /dev/pts "$DIR/dev/pts"
    if [ "${1:-}" = repo ]; then do_mount "$FEMREG_ROOT" "$DIR/femreg"; fi
}

# Re-exec this script inside a private mount namespace if we can (and are not in one yet).
enter_mount_namespace() {
    if [ -z "${FEMREG_IN_MNTNS:-}" ] && unshare --mount --propagation private true 2>/dev/null; then
        FEMREG_IN_MNTNS=1 exec unshare --mount --propagation private "$SELF" "$@"
    fi
}

# Environment inside the chroot: clean, plus what tests and BLAS need from outside.
chroot_env() {
    local v
    CHROOT_ENV=(
        PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin
        HOME=/root XDG_CACHE_HOME=/root/.cache LANG=C.UTF-8
        PYTHONPATH=/femreg PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1
        OMPI_ALLOW_RUN_AS_ROOT=1 OMPI_ALLOW_RUN_AS_ROOT_CONFIRM=1
    )
    for v in $(compgen -e); do
        case "$v" in
            CI|TERM|FEMREG_*|OPENBLAS_*|OMP_NUM_THREADS|PETSC_OPTIONS|PYTEST_ADDOPTS)
                CHROOT_ENV+=("$v=${!v}") ;;
        esac
    done
}

# ---- build / verify ----------------------------------------------------------------------
# All packages installed and DOLFINx importable (in the mount namespace, with /proc etc.).
cmd_verify() {
    enter_mount_namespace verify-in-ns
    verify_in_ns
}
verify_in_ns() {
    local missing
    setup_mounts
    missing="$(chroot "$DIR" dpkg-query -W -f='${Package} ${db:Status-Status}\n' "${FEMREG_RUNTIME_PKGS[@]}" 2>&1 \
               | awk '$2 != "installed"' || true)"
    [ -z "$missing" ] || { log "chroot packages not installed: $missing"; return 1; }
    chroot "$DIR" /usr/bin/env -i PATH=/usr/bin:/bin HOME=/root \
        /usr/bin/python3 -c 'import dolfinx, gmsh, scipy, pytest, mpi4py, petsc4py, matplotlib, meshio'
}
verify_chroot() { "$SELF" verify; }

build_chroot() {
    local tmp="$DIR.partial.$$" inc
    inc="$(IFS=,; echo "${FEMREG_RUNTIME_PKGS[*]}")"
    apt_install_missing mmdebstrap
    [ -z "$(mounts_under "$DIR")" ] || die "refusing to delete $DIR: still mounted: $(mounts_under "$DIR" | tr '\n' ' ')"
    rm -rf --one-file-system "$DIR" "$DIR".partial.*
    local logf="$FEMREG_CHROOT_BASE/chroot-$SUITE.build.log"
    log "building the $SUITE chroot with mmdebstrap (2-4 min, ~3 GB; log: $logf): $inc"
    trap "rm -rf --one-file-system '$tmp'" EXIT
    if ! mmdebstrap --variant=apt --include="$inc" "$SUITE" "$tmp" >"$logf" 2>&1; then
        tail -n 40 "$logf" >&2
        die "mmdebstrap failed (full log: $logf)"
    fi
    grep -a '^I: success' "$logf" >&2 || true
    mv "$tmp" "$DIR"
    trap - EXIT
}

# Install the missing packages into an existing (unstamped) chroot, with /proc etc. mounted.
cmd_complete() {
    enter_mount_namespace complete-in-ns
    complete_in_ns
}
complete_in_ns() {
    local logf="$FEMREG_CHROOT_BASE/chroot-$SUITE.apt.log"
    setup_mounts
    log "apt-get install in the chroot (log: $logf)"
    chroot "$DIR" /usr/bin/env -i PATH=/usr/sbin:/usr/bin:/sbin:/bin HOME=/root \
        DEBIAN_FRONTEND=noninteractive sh -ec "apt-get update -q && apt-get install -y -q ${FEMREG_RUNTIME_PKGS[*]}" \
        >"$logf" 2>&1 || { tail -n 30 "$logf" >&2; return 1; }
}

cmd_ensure() {
    need_root ensure
    take_lock -x
    wait_foreign_build
    if [ -f "$STAMP" ] && [ "$(cat "$STAMP")" = "$(stamp_text)" ] && [ -x "$DIR/usr/bin/python3" ]; then
        log "reusing the $SUITE chroot at $DIR"
        return 0
    fi
    if [ -f "$STAMP" ] && ! grep -qx "suite=$SUITE" "$STAMP"; then
        log "suite changed since $DIR was built: rebuilding"
        build_chroot
    elif [ -x "$DIR/usr/bin/python3" ] && [ -x "$DIR/usr/bin/dpkg" ] \
         && [ -z "$(chroot "$DIR" dpkg --audit 2>&1)" ]; then
        if [ -f "$STAMP" ]; then
            log "package list changed since $DIR was built: installing what is missing"
        else
            log "adopting the existing unstamped $SUITE chroot at $DIR (installing what is missing)"
        fi
        rm -f "$STAMP"
        if ! "$SELF" complete || ! verify_chroot; then
            log "could not complete $DIR: rebuilding it"
            build_chroot
        fi
    else
        [ -e "$DIR" ] && log "$DIR is incomplete: rebuilding it"
        build_chroot
    fi
    verify_chroot || die "the $SUITE chroot at $DIR does not work after building it"
    "$SELF" venv || die "could not make the venv $FEMREG_CHROOT_VENV in the $SUITE chroot"
    stamp_text > "$STAMP"
    log "$SUITE chroot ready at $DIR: $(chroot "$DIR" dpkg-query -W -f='${Version}' python3-dolfinx-real | sed 's/^/python3-dolfinx-real /')"
}

# The chroot's venv: Debian's Python with system site packages and the optional PyPI packages
# (libigl) under Debian's pins, made by the same common.sh functions as the host's .venv. pip
# inside reaches PyPI with the host's CA bundle (a bare mmdebstrap chroot lacks the machine's
# extra CA certificates).
cmd_venv() {
    enter_mount_namespace venv-in-ns
    venv_in_ns
}
venv_in_ns() {
    setup_mounts repo
    chroot_env
    cp /etc/ssl/certs/ca-certificates.crt "$DIR/etc/ssl/certs/femreg-host-ca-bundle.crt"
    chroot "$DIR" /usr/bin/env -i "${CHROOT_ENV[@]}" PIP_CERT=/etc/ssl/certs/femreg-host-ca-bundle.crt \
        PIP_DISABLE_PIP_VERSION_CHECK=1 /bin/bash -c \
        '. /femreg/scripts/common.sh && debian_venv "$FEMREG_CHROOT_VENV" && { venv_pip_optional "$FEMREG_CHROOT_VENV" "${FEMREG_VENV_OPTIONAL_PIP[@]}" || true; } && "$FEMREG_CHROOT_VENV/bin/python" -c "import dolfinx"'
}

cmd_run() {  # cmd_run CMD...   (cwd /femreg inside)
    [ "$#" -gt 0 ] || die "usage: $0 run CMD [ARG...]"
    need_root run "$@"
    [ -f "$STAMP" ] || die "no complete chroot at $DIR: run '$0 ensure' (or 'make test-chroot') first"
    enter_mount_namespace run-in-ns "$@"
    run_in_ns "$@"
}

run_in_ns() {
    take_lock -s
    setup_mounts repo
    chroot_env
    local rc=0
    chroot "$DIR" /usr/bin/env -i "${CHROOT_ENV[@]}" /bin/sh -c 'cd /femreg && exec "$@"' sh "$@" || rc=$?
    undo_mounts
    return "$rc"
}

case "${1:-}" in
    ensure) cmd_ensure ;;
    run) shift; cmd_run "$@" ;;
    run-in-ns) shift; run_in_ns "$@" ;;            # internal: already in the mount namespace
    shell) need_root shell; cmd_run bash -l ;;
    complete) cmd_complete ;;                      # internal: see cmd_ensure
    complete-in-ns) complete_in_ns ;;              # internal: already in the mount namespace
    verify) cmd_verify ;;                          # internal: see cmd_ensure
    venv) cmd_venv ;;                              # internal: see cmd_ensure
    venv-in-ns) venv_in_ns ;;
    verify-in-ns) verify_in_ns ;;
    path) echo "$DIR" ;;
    remove)
        need_root remove; take_lock -x
        [ -z "$(mounts_under "$DIR")" ] || die "refusing to delete $DIR: still mounted"
        rm -rf --one-file-system "$DIR" ;;
    *) sed -n '2,8p' "$SELF" | sed 's/^# \{0,1\}//'; exit 2 ;;
esac
