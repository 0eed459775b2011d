#!/usr/bin/env bash
# docker/verify.sh: prove that docker/Dockerfile builds an image whose server
# serves, on a machine with no Docker engine and no registry access.
#
#   1. builds the two binaries on the host (cargo build --release ...);
#   2. makes a local stand-in for debian:bookworm-slim (debootstrap minbase
#      from the host's Debian mirror + podman import), cached between runs;
#   3. builds the `runtime-prebuilt` target of docker/Dockerfile with
#      `podman --storage-driver vfs build --isolation chroot` (the same
#      runtime-base stage as the default target; only the binaries' origin
#      differs);
#   4. checks the image's config (non-root user, exposed ports, HEALTHCHECK,
#      entrypoint), exports its root filesystem, checks with ldd inside it
#      that the runtime has every shared library;
#   5. starts the image's own ENTRYPOINT+CMD with the image's Env, as the
#      image's USER, with chroot on the root filesystem mounted read-only, on
#      a free loopback port (`podman run` is refused by this sandbox); runs
#      the image's own HEALTHCHECK command until it passes, then one
#      `freepush plan`; reads /metrics and stops the server with SIGTERM
#      (those two only warn);
#   6. cleans up (server, mounts, temp dirs, container, image) on any exit.
#
# Exit 0 only after the health check and the Plan call both succeeded, or
# with a line starting "verify.sh: skipped:" when podman cannot be had here
# (SKIP_PODMAN=1, not root, or podman not installable).
#
# Environment:
#   SKIP_PODMAN=1                skip (exit 0)
#   FREEPUSH_VERIFY_CACHE=DIR    cache (base image, podman storage); default
#                                /var/cache/freepush-verify
#   FREEPUSH_VERIFY_REFRESH=1    rebuild the cached base image
#   FREEPUSH_BIN_DIR=DIR         take freepush-server and freepush from DIR
#                                instead of running cargo build
#   FREEPUSH_DEBIAN_MIRROR=URL   Debian mirror (default: the host's apt one)
#   FREEPUSH_VERIFY_START_TIMEOUT=S  wait for the health check (default 90)
#   FREEPUSH_VERIFY_PLAN_TIMEOUT=S   one Plan call (default 120)
#   FREEPUSH_VERIFY_KEEP=1       keep the work dir and image (debugging)
#   FREEPUSH_VERIFY_FULL=1       test the default multi-stage build instead:
#                                a stand-in rust:*-bookworm image made from the
#                                host's toolchain, cargo build inside podman
#                                build (crates from crates.io); several minutes
set -euo pipefail

SCRIPT_START=$SECONDS
REPO=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
CACHE=${FREEPUSH_VERIFY_CACHE:-/var/cache/freepush-verify}
START_TIMEOUT=${FREEPUSH_VERIFY_START_TIMEOUT:-90}
PLAN_TIMEOUT=${FREEPUSH_VERIFY_PLAN_TIMEOUT:-120}
# Bump when the base-image recipe below changes, to rebuild caches.
BASE_RECIPE=2
BASE_REF=docker.io/library/debian:bookworm-slim
CACHE_REF=localhost/freepush-verify-base:cache
IMAGE_REF=localhost/freepush-verify:run$$
CONTAINER=freepush-verify-$$

log() { printf 'verify.sh [+%3ds] %s\n' "$((SECONDS - SCRIPT_START))" "$*"; }
die() {
    printf 'verify.sh: FAIL: %s\n' "$*" >&2
    exit 1
}
skip() {
    printf 'verify.sh: skipped: %s\n' "$*"
    exit 0
}

# ---------------------------------------------------------------- preflight
if [[ ${SKIP_PODMAN:-0} == 1 ]]; then
    skip "SKIP_PODMAN=1"
fi
if [[ $(id -u) != 0 ]]; then
    skip "needs root (podman with vfs storage, chroot and bind mounts); run as root to verify the image"
fi

missing=()
for tool in podman debootstrap; do
    command -v "$tool" >/dev/null 2>&1 || missing+=("$tool")
done
for tool in chroot mount umount flock timeout tar; do
    command -v "$tool" >/dev/null 2>&1 || die "$tool not found"
done
if ((${#missing[@]})); then
    if ! command -v apt-get >/dev/null 2>&1; then
        skip "podman/debootstrap missing (${missing[*]}) and no apt-get to install them"
    fi
    log "installing ${missing[*]} with apt-get"
    if ! { DEBIAN_FRONTEND=noninteractive timeout 600 apt-get update -qq &&
        DEBIAN_FRONTEND=noninteractive timeout 900 apt-get install -y -qq --no-install-recommends \
            podman debootstrap uidmap ca-certificates; } >/tmp/freepush-verify-apt.log 2>&1; then
        tail -n 20 /tmp/freepush-verify-apt.log >&2 || true
        skip "podman cannot be installed on this machine (apt-get failed; log above)"
    fi
    for tool in podman debootstrap; do
        command -v "$tool" >/dev/null 2>&1 || skip "$tool still missing after apt-get install"
    done
fi

mkdir -p "$CACHE"
# One run at a time per cache (the podman storage below is private to us).
exec 9>"$CACHE/lock"
flock -w 900 9 || die "another verify.sh holds $CACHE/lock for more than 15 min"

# podman's big temporary files and buildah's RUN --mount=type=cache
# directories go under the cache too, not /var/tmp.
mkdir -p "$CACHE/tmp"
PODMAN=(env TMPDIR="$CACHE/tmp" podman --storage-driver vfs --root "$CACHE/storage" --runroot "$CACHE/runroot"
    --events-backend file --cgroup-manager cgroupfs)

# ------------------------------------------------------------- cleanup trap
WORK=""
ROOTFS=""
SERVER_PID=""
MOUNTS=()

kill_rootfs_procs() {
    # Every process whose root is our chroot was started by this script.
    [[ -n $ROOTFS && -d $ROOTFS ]] || return 0
    local p root sig
    for sig in TERM KILL; do
        for p in /proc/[0-9]*; do
            root=$(readlink "$p/root" 2>/dev/null) || continue
            if [[ $root == "$ROOTFS" ]]; then kill "-$sig" "${p#/proc/}" 2>/dev/null || true; fi
        done
        [[ $sig == TERM ]] && sleep 1
    done
}

unmount_all() {
    local i m
    for ((i = ${#MOUNTS[@]} - 1; i >= 0; i--)); do
        m=${MOUNTS[i]}
        umount "$m" 2>/dev/null || umount -R "$m" 2>/dev/null || umount -l "$m" 2>/dev/null || true
    done
    MOUNTS=()
}

still_mounted_under() {
    # Any mount point at or under $1?
    awk -v d="$1" '$2 == d || index($2, d "/") == 1 { found = 1 } END { exit !found }' /proc/self/mounts
}

cleanup() {
    local rc=$?
    set +e
    if [[ -n $SERVER_PID ]] && kill -0 "$SERVER_PID" 2>/dev/null; then
        kill -TERM "$SERVER_PID" 2>/dev/null
        for _ in $(seq 1 50); do kill -0 "$SERVER_PID" 2>/dev/null || break; sleep 0.2; done
        kill -KILL "$SERVER_PID" 2>/dev/null
    fi
    kill_rootfs_procs
    unmount_all
    if [[ ${FREEPUSH_VERIFY_KEEP:-0} == 1 ]]; then
        [[ -n $WORK ]] && echo "verify.sh: kept $WORK and image $IMAGE_REF (FREEPUSH_VERIFY_KEEP=1)" >&2
    else
        "${PODMAN[@]}" rm -f "$CONTAINER" >/dev/null 2>&1
        "${PODMAN[@]}" rmi -f "$IMAGE_REF" >/dev/null 2>&1
        # Untagged layers of the build stage (FREEPUSH_VERIFY_FULL=1): vfs
        # stores every layer as a full copy, so they would add up.
        [[ ${FULL:-0} == 1 ]] && "${PODMAN[@]}" image prune -f >/dev/null 2>&1
        if [[ -n $WORK && -d $WORK ]]; then
            if still_mounted_under "$WORK"; then
                echo "verify.sh: WARNING: something is still mounted under $WORK; not removing it" >&2
            else
                rm -rf --one-file-system "$WORK"
            fi
        fi
    fi
    exit "$rc"
}
trap cleanup EXIT
trap 'exit 130' INT
trap 'exit 143' TERM

# Leftovers of a run that was killed before its trap ran (we hold the lock,
# so nothing else uses them).
for old in "$CACHE"/work.*; do
    [[ -d $old ]] || continue
    awk -v d="$old" 'index($2, d "/") == 1 || $2 == d { print $2 }' /proc/self/mounts |
        sort -r | while read -r m; do umount "$m" 2>/dev/null || umount -l "$m"; done
    still_mounted_under "$old" || rm -rf --one-file-system "$old"
done
rm -rf "$CACHE/runroot"
"${PODMAN[@]}" ps -a --format '{{.Names}}' 2>/dev/null | grep '^freepush-verify-' |
    xargs -r "${PODMAN[@]}" rm -f >/dev/null 2>&1 || true
"${PODMAN[@]}" images --format '{{.Repository}}:{{.Tag}}' 2>/dev/null | grep '^localhost/freepush-verify:' |
    xargs -r "${PODMAN[@]}" rmi -f >/dev/null 2>&1 || true

WORK=$(mktemp -d "$CACHE/work.XXXXXX")

# ----------------------------------------------------------------- binaries
FULL=${FREEPUSH_VERIFY_FULL:-0}
if [[ $FULL == 1 ]]; then
    log "FREEPUSH_VERIFY_FULL=1: the default multi-stage build (binaries from the build stage)"
elif [[ -n ${FREEPUSH_BIN_DIR:-} ]]; then
    BIN_DIR=$(cd "$FREEPUSH_BIN_DIR" && pwd)
    log "using prebuilt binaries from $BIN_DIR (FREEPUSH_BIN_DIR)"
else
    command -v cargo >/dev/null 2>&1 || die "cargo not found (or set FREEPUSH_BIN_DIR)"
    log "cargo build --release -p freepush-server -p freepush-client"
    if ! (cd "$REPO" && timeout 3600 cargo build --release -p freepush-server -p freepush-client) \
        >"$WORK/cargo.log" 2>&1; then
        tail -n 40 "$WORK/cargo.log" >&2
        die "cargo build failed (last lines above)"
    fi
    BIN_DIR=${CARGO_TARGET_DIR:-$REPO/target}/release
    [[ $BIN_DIR == /* ]] || BIN_DIR=$REPO/$BIN_DIR
fi
if [[ $FULL != 1 ]]; then
    for b in freepush-server freepush; do
        [[ -x $BIN_DIR/$b ]] || die "$BIN_DIR/$b is missing or not executable"
    done
fi

# --------------------------------------------------------------- base image
deb822_uri() { # $1 = main|security: first URI of an enabled deb822 stanza of that kind
    awk -v want="$1" '
        function emit() {
            if (u != "" && s != "" && t ~ /(^| )deb( |$)/ && en !~ /no/ &&
                ((want == "security") == (s ~ /security/))) { print u; found = 1; exit }
            u = ""; s = ""; t = ""; en = ""
        }
        FNR == 1 && NR != 1 { emit() }
        /^[[:space:]]*$/ { emit(); next }
        /^URIs:/    { u = $2 }
        /^Suites:/  { s = $0 }
        /^Types:/   { t = $0 }
        /^Enabled:/ { en = $2 }
        END { if (!found) emit() }
    ' /etc/apt/sources.list.d/*.sources 2>/dev/null | head -n 1
}
debian_mirror() {
    # The URI apt uses for the main Debian archive (deb822 or one-line form).
    local uri
    uri=$(deb822_uri main)
    if [[ -z $uri ]]; then
        uri=$(awk '$1 == "deb" { i = 2; if ($2 ~ /^\[/) { while ($i !~ /\]$/) i++; i++ }
                                  if ($(i + 1) !~ /security/) { print $i; exit } }' \
            /etc/apt/sources.list /etc/apt/sources.list.d/*.list 2>/dev/null | head -n 1)
    fi
    echo "${uri:-http://deb.debian.org/debian}"
}
security_mirror() {
    local uri
    uri=$(deb822_uri security)
    echo "${uri:-}"
}

BASE_TAR=$CACHE/debian-bookworm-slim.r$BASE_RECIPE.tar
make_base_tar() {
    local mirror security root
    mirror=${FREEPUSH_DEBIAN_MIRROR:-$(debian_mirror)}
    security=$(security_mirror)
    root=$WORK/debootstrap
    log "debootstrap --variant=minbase bookworm from $mirror (cached afterwards)"
    if ! timeout 900 debootstrap --variant=minbase bookworm "$root" "$mirror" >"$WORK/debootstrap.log" 2>&1; then
        tail -n 30 "$WORK/debootstrap.log" >&2
        die "debootstrap failed (last lines above)"
    fi
    # Make it look like the official debian:bookworm-slim: no docs, man
    # pages or translations installed later, no apt caches, empty /dev.
    mkdir -p "$root/etc/dpkg/dpkg.cfg.d" "$root/etc/apt/apt.conf.d"
    cat >"$root/etc/dpkg/dpkg.cfg.d/docker" <<'EOF'
path-exclude /usr/share/doc/*
path-include /usr/share/doc/*/copyright
path-exclude /usr/share/man/*
path-exclude /usr/share/groff/*
path-exclude /usr/share/info/*
path-exclude /usr/share/lintian/*
path-exclude /usr/share/locale/*
EOF
    cat >"$root/etc/apt/apt.conf.d/docker-clean" <<'EOF'
DPkg::Post-Invoke { "rm -f /var/cache/apt/archives/*.deb /var/cache/apt/archives/partial/*.deb /var/cache/apt/*.bin || true"; };
APT::Update::Post-Invoke { "rm -f /var/cache/apt/archives/*.deb /var/cache/apt/archives/partial/*.deb /var/cache/apt/*.bin || true"; };
Dir::Cache::pkgcache "";
Dir::Cache::srcpkgcache "";
EOF
    echo 'Acquire::Languages "none";' >"$root/etc/apt/apt.conf.d/docker-no-languages"
    rm -f "$root/etc/apt/sources.list"
    {
        printf 'Types: deb\nURIs: %s\nSuites: bookworm bookworm-updates\nComponents: main\n' "$mirror"
        printf 'Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg\n'
        if [[ -n $security ]]; then
            printf '\nTypes: deb\nURIs: %s\nSuites: bookworm-security\nComponents: main\n' "$security"
            printf 'Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg\n'
        fi
    } >"$root/etc/apt/sources.list.d/debian.sources"
    find "$root/usr/share/doc" -mindepth 2 ! -name copyright ! -type d -delete 2>/dev/null || true
    rm -rf "${root:?}"/usr/share/man/* "${root:?}"/usr/share/info/* "${root:?}"/usr/share/locale/* \
        "${root:?}"/var/lib/apt/lists/* "${root:?}"/var/cache/apt/archives/*.deb "${root:?}"/var/cache/apt/*.bin \
        "${root:?}"/var/log/*.log "${root:?}"/var/log/apt/* "${root:?}"/dev/* "${root:?}"/etc/hostname
    : >"$root/etc/machine-id" 2>/dev/null || true
    tar -C "$root" --numeric-owner -cf "$BASE_TAR.tmp" .
    mv "$BASE_TAR.tmp" "$BASE_TAR"
    rm -rf --one-file-system "$root"
}

if [[ ${FREEPUSH_VERIFY_REFRESH:-0} == 1 ]]; then
    log "FREEPUSH_VERIFY_REFRESH=1: dropping the cached base image"
    rm -f "$CACHE"/debian-bookworm-slim.*.tar
    "${PODMAN[@]}" rmi -f "$CACHE_REF" "$BASE_REF" >/dev/null 2>&1 || true
fi
# The stand-in base lives only in this script's private podman storage, so it
# never shadows a real debian:bookworm-slim elsewhere on the machine.
BASE_LABEL=freepush.verify.base-recipe
if [[ $("${PODMAN[@]}" image inspect --format "{{index .Labels \"$BASE_LABEL\"}}" "$BASE_REF" 2>/dev/null) == "$BASE_RECIPE" ]]; then
    log "base image $BASE_REF: cached"
else
    [[ -f $BASE_TAR ]] || make_base_tar
    rm -f "$CACHE"/debian-bookworm-slim.*.tar.tmp
    for old in "$CACHE"/debian-bookworm-slim.*.tar; do
        [[ $old == "$BASE_TAR" ]] || rm -f "$old"
    done
    log "podman import $BASE_REF (local stand-in built by debootstrap)"
    "${PODMAN[@]}" rmi -f "$CACHE_REF" "$BASE_REF" >/dev/null 2>&1 || true
    "${PODMAN[@]}" import --quiet \
        --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
        --change 'CMD ["bash"]' \
        --change "LABEL $BASE_LABEL=$BASE_RECIPE" \
        "$BASE_TAR" "$BASE_REF" >/dev/null || die "podman import failed"
fi

# -------------------------------------------------------------------- build
BUILD=("${PODMAN[@]}" build --isolation chroot --pull=never --format docker --layers
    -f "$REPO/docker/Dockerfile")

build_step() { # build_step WHAT CONTEXT BUILD-ARGS...
    local what=$1 ctx=$2
    shift 2
    log "podman build $what"
    if ! timeout "${BUILD_TIMEOUT:-900}" "${BUILD[@]}" "$@" "$ctx" >"$WORK/build.log" 2>&1; then
        tail -n 40 "$WORK/build.log" >&2
        die "podman build $what failed (last lines above)"
    fi
}

# Stand-in for the official rust:<version>-bookworm image (which cannot be
# pulled here): the local bookworm base, the build tools of buildpack-deps
# that -sys crates use, and the host's own Rust toolchain.
make_rust_image() { # make_rust_image REF VERSION
    local ref=$1 version=$2 sysroot rctx tc
    sysroot=$(rustc --print sysroot)
    rctx=$WORK/rust-context
    tc=usr/local/rustup/toolchains/$version-x86_64-unknown-linux-gnu
    log "making a stand-in Rust image $ref from the host's toolchain (cached afterwards)"
    mkdir -p "$rctx/tree/$tc" "$rctx/tree/usr/local/cargo/bin" "$rctx/tree/etc/ssl/certs"
    (cd "$sysroot" && tar --exclude=./share/doc -cf - .) | tar -C "$rctx/tree/$tc" -xf -
    for b in cargo rustc rustdoc; do
        ln -s "/$tc/bin/$b" "$rctx/tree/usr/local/cargo/bin/$b"
    done
    # The host's CA bundle: cargo inside the build reaches crates.io through
    # the same network as the host, which may need the CAs the host trusts.
    cp /etc/ssl/certs/ca-certificates.crt "$rctx/tree/etc/ssl/certs/ca-certificates.crt" ||
        die "no /etc/ssl/certs/ca-certificates.crt on the host"
    cat >"$rctx/Dockerfile" <<EOF
FROM $BASE_REF
RUN apt-get update && apt-get install -y --no-install-recommends \\
        ca-certificates curl git gcc libc6-dev make pkg-config libssl-dev zlib1g-dev xz-utils \\
    && rm -rf /var/lib/apt/lists/*
COPY tree/ /
ENV RUSTUP_HOME=/usr/local/rustup CARGO_HOME=/usr/local/cargo RUST_VERSION=$version \\
    PATH=/usr/local/cargo/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin
EOF
    if ! timeout 900 "${PODMAN[@]}" build --isolation chroot --pull=never --format docker --layers \
        -t "$ref" "$rctx" >"$WORK/rust-image.log" 2>&1; then
        tail -n 30 "$WORK/rust-image.log" >&2
        die "could not build the stand-in Rust image"
    fi
    rm -rf --one-file-system "$rctx"
}

# runtime-base is tagged so that its apt layer survives the removal of the
# per-run image and stays cached for the next run.
BASE_STEP="--target runtime-base (apt-get install coinor-libipopt1v5; cached after the first run)"
if [[ $FULL == 1 ]]; then
    command -v rustc >/dev/null 2>&1 || die "FREEPUSH_VERIFY_FULL=1 needs the host's rustc"
    rust_version=$(rustc --version | awk '{ print $2 }')
    RUST_REF=localhost/freepush-verify-rust:$rust_version-bookworm
    "${PODMAN[@]}" image exists "$RUST_REF" || make_rust_image "$RUST_REF" "$rust_version"
    build_step "$BASE_STEP" "$REPO" --target runtime-base -t "$CACHE_REF"
    BUILD_TIMEOUT=3600 build_step "of the default target on $RUST_REF (cargo build inside: minutes)" \
        "$REPO" --build-arg RUST_IMAGE="$RUST_REF" -t "$IMAGE_REF"
else
    CTX=$WORK/context
    mkdir -p "$CTX"
    cp "$BIN_DIR/freepush-server" "$BIN_DIR/freepush" "$CTX/"
    build_step "$BASE_STEP" "$CTX" --target runtime-base -t "$CACHE_REF"
    build_step "--target runtime-prebuilt (adds the host-built binaries)" \
        "$CTX" --target runtime-prebuilt -t "$IMAGE_REF"
fi

# ---------------------------------------------------------- image's config
fmt() {
    "${PODMAN[@]}" image inspect --format "$1" "$IMAGE_REF" || die "podman image inspect --format '$1' failed"
}
lines() { # lines ARRAY TEMPLATE: one array element per printed line
    local out
    out=$(fmt "$2")
    mapfile -t "$1" < <(sed '/^$/d' <<<"$out")
}
IMG_USER=$(fmt '{{.Config.User}}')
IMG_WORKDIR=$(fmt '{{.Config.WorkingDir}}')
# shellcheck disable=SC2016 # a Go template, not shell
IMG_PORTS=$(fmt '{{range $p, $v := .Config.ExposedPorts}}{{$p}} {{end}}')
lines IMG_ENV '{{range .Config.Env}}{{println .}}{{end}}'
lines IMG_ENTRY '{{range .Config.Entrypoint}}{{println .}}{{end}}'
lines IMG_CMD '{{range .Config.Cmd}}{{println .}}{{end}}'
lines IMG_HC '{{if .HealthCheck}}{{range .HealthCheck.Test}}{{println .}}{{end}}{{end}}'
IMG_HC_TIMEOUT=$(fmt '{{if .HealthCheck}}{{.HealthCheck.Timeout.Seconds}}{{end}}')

[[ -n $IMG_USER && $IMG_USER != root && ${IMG_USER%%:*} != 0 && $IMG_USER != root:* ]] ||
    die "image USER is '$IMG_USER': it must be a non-root user"
for port in 50051/tcp 9090/tcp; do
    [[ " $IMG_PORTS " == *" $port "* ]] || die "image does not EXPOSE $port (has: $IMG_PORTS)"
done
((${#IMG_ENTRY[@]})) || die "image has no ENTRYPOINT"
((${#IMG_HC[@]} >= 2)) || die "image has no HEALTHCHECK (was it built with --format docker?)"
[[ ${IMG_HC[0]} == CMD || ${IMG_HC[0]} == CMD-SHELL ]] || die "unexpected HEALTHCHECK test ${IMG_HC[*]}"
[[ "${IMG_HC[*]}" == *"freepush health"* ]] || die "HEALTHCHECK does not use 'freepush health': ${IMG_HC[*]}"
HC_TIMEOUT=${IMG_HC_TIMEOUT%%.*}
[[ $HC_TIMEOUT =~ ^[0-9]+$ ]] && ((HC_TIMEOUT > 0)) || HC_TIMEOUT=30 # docker's default
log "image: user $IMG_USER, ports $IMG_PORTS, entrypoint ${IMG_ENTRY[*]} ${IMG_CMD[*]}, healthcheck ${IMG_HC[*]:1}"

# ------------------------------------------------------------------- rootfs
ROOTFS=$WORK/rootfs
mkdir -p "$ROOTFS"
log "exporting the image's root filesystem"
"${PODMAN[@]}" create --name "$CONTAINER" "$IMAGE_REF" >/dev/null || die "podman create failed"
timeout 300 "${PODMAN[@]}" export "$CONTAINER" | tar -C "$ROOTFS" --numeric-owner -xf - ||
    die "podman export failed"
"${PODMAN[@]}" rm -f "$CONTAINER" >/dev/null 2>&1 || true

# Resolve USER (name or number, with or without group) in the image's files.
user_part=${IMG_USER%%:*}
group_part=""
[[ $IMG_USER == *:* ]] && group_part=${IMG_USER#*:}
if [[ $user_part =~ ^[0-9]+$ ]]; then
    RUN_UID=$user_part
    pw=$(awk -F: -v u="$user_part" '$3 == u { print; exit }' "$ROOTFS/etc/passwd")
else
    pw=$(awk -F: -v u="$user_part" '$1 == u { print; exit }' "$ROOTFS/etc/passwd")
    [[ -n $pw ]] || die "USER $user_part is not in the image's /etc/passwd"
    RUN_UID=$(cut -d: -f3 <<<"$pw")
fi
if [[ -z $group_part ]]; then
    [[ -n $pw ]] || die "USER $IMG_USER has no group and no /etc/passwd entry"
    RUN_GID=$(cut -d: -f4 <<<"$pw")
elif [[ $group_part =~ ^[0-9]+$ ]]; then
    RUN_GID=$group_part
else
    RUN_GID=$(awk -F: -v g="$group_part" '$1 == g { print $3; exit }' "$ROOTFS/etc/group")
    [[ -n $RUN_GID ]] || die "group $group_part is not in the image's /etc/group"
fi
RUN_HOME=$(cut -d: -f6 <<<"$pw")
RUN_HOME=${RUN_HOME:-/}
((RUN_UID != 0)) || die "image USER resolves to uid 0"

# A container's minimal /dev, /proc and /tmp, on a read-only root filesystem
# as in docker/k8s/deployment.yaml (readOnlyRootFilesystem, /tmp emptyDir).
mkdir -p "$ROOTFS/dev" "$ROOTFS/proc" "$ROOTFS/tmp"
for dev in null zero random urandom; do
    rm -f "$ROOTFS/dev/$dev"
    : >"$ROOTFS/dev/$dev"
done
ln -sfn /proc/self/fd "$ROOTFS/dev/fd"
if mount --bind "$ROOTFS" "$ROOTFS"; then
    MOUNTS+=("$ROOTFS")
    if mount -o remount,bind,ro "$ROOTFS"; then
        log "root filesystem mounted read-only"
    else
        log "WARNING: could not remount the root filesystem read-only; running it writable"
    fi
else
    log "WARNING: could not bind-mount the root filesystem; running it writable"
fi
for dev in null zero random urandom; do
    mount --bind "/dev/$dev" "$ROOTFS/dev/$dev" || die "cannot bind-mount /dev/$dev into the rootfs"
    MOUNTS+=("$ROOTFS/dev/$dev")
done
if mount -t proc proc "$ROOTFS/proc" 2>/dev/null; then
    MOUNTS+=("$ROOTFS/proc")
else
    mount --rbind /proc "$ROOTFS/proc" || die "cannot mount /proc in the rootfs"
    mount --make-rslave "$ROOTFS/proc" 2>/dev/null || true
    MOUNTS+=("$ROOTFS/proc")
fi
mount -t tmpfs -o mode=1777,size=64m tmpfs "$ROOTFS/tmp" || die "cannot mount a tmpfs on the rootfs's /tmp"
MOUNTS+=("$ROOTFS/tmp")

# ------------------------------------------------------------------- ports
free_port() {
    if command -v python3 >/dev/null 2>&1; then
        python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1]); s.close()'
        return
    fi
    local p
    for _ in $(seq 1 200); do
        p=$((20000 + RANDOM % 40000))
        if ! (exec 3<>"/dev/tcp/127.0.0.1/$p") 2>/dev/null; then
            echo "$p"
            return
        fi
    done
    die "no free loopback port found"
}
PORT=$(free_port)
MPORT=$(free_port)
while [[ $MPORT == "$PORT" ]]; do MPORT=$(free_port); done

CONTAINER_ENV=(HOME="$RUN_HOME" HOSTNAME=freepush-verify "${IMG_ENV[@]}"
    FREEPUSH_LISTEN="127.0.0.1:$PORT" FREEPUSH_METRICS_LISTEN="127.0.0.1:$MPORT")

# in_image CMD...: run CMD inside the rootfs as the image's user, in its
# WORKDIR, with exactly the container environment (image Env + overrides).
in_image() {
    chroot --userspec="$RUN_UID:$RUN_GID" --groups="$RUN_GID" "$ROOTFS" \
        /usr/bin/env -i -C "${IMG_WORKDIR:-/}" "${CONTAINER_ENV[@]}" "$@"
}

log "ldd inside the image"
for b in freepush-server freepush; do
    path=$(in_image /bin/sh -c "command -v $b") || die "$b is not on the image's PATH"
    if ! ldd_out=$(in_image /usr/bin/ldd "$path" 2>&1); then
        die "ldd $path failed inside the image: $ldd_out"
    fi
    if grep -q 'not found' <<<"$ldd_out"; then
        grep 'not found' <<<"$ldd_out" >&2
        die "$path needs shared libraries the image lacks (above)"
    fi
done

# ------------------------------------------------------------------- server
LOG=$WORK/server.log
log "starting the image's entrypoint under chroot as uid $RUN_UID: ${IMG_ENTRY[*]} ${IMG_CMD[*]} (gRPC 127.0.0.1:$PORT, metrics 127.0.0.1:$MPORT)"
# Not through in_image: a function would run in a subshell and $! would not
# be the server. chroot execs env, which execs the server: one PID.
chroot --userspec="$RUN_UID:$RUN_GID" --groups="$RUN_GID" "$ROOTFS" \
    /usr/bin/env -i -C "${IMG_WORKDIR:-/}" "${CONTAINER_ENV[@]}" "${IMG_ENTRY[@]}" "${IMG_CMD[@]}" \
    >"$LOG" 2>&1 </dev/null &
SERVER_PID=$!

server_died() {
    echo "---- server log (last 40 lines) ----" >&2
    tail -n 40 "$LOG" >&2
    echo "------------------------------------" >&2
    die "$*"
}

run_healthcheck() {
    if [[ ${IMG_HC[0]} == CMD-SHELL ]]; then
        timeout "$HC_TIMEOUT" chroot --userspec="$RUN_UID:$RUN_GID" --groups="$RUN_GID" "$ROOTFS" \
            /usr/bin/env -i -C "${IMG_WORKDIR:-/}" "${CONTAINER_ENV[@]}" /bin/sh -c "${IMG_HC[1]}"
    else
        timeout "$HC_TIMEOUT" chroot --userspec="$RUN_UID:$RUN_GID" --groups="$RUN_GID" "$ROOTFS" \
            /usr/bin/env -i -C "${IMG_WORKDIR:-/}" "${CONTAINER_ENV[@]}" "${IMG_HC[@]:1}"
    fi
}

log "waiting up to ${START_TIMEOUT}s for the image's HEALTHCHECK to pass"
deadline=$((SECONDS + START_TIMEOUT))
attempts=0
while :; do
    if ! kill -0 "$SERVER_PID" 2>/dev/null; then
        server_rc=0
        wait "$SERVER_PID" || server_rc=$?
        SERVER_PID=""
        server_died "server exited with status $server_rc before it was healthy"
    fi
    attempts=$((attempts + 1))
    if run_healthcheck >"$WORK/health.out" 2>&1; then
        break
    fi
    ((SECONDS < deadline)) || {
        echo "---- last health check output ----" >&2
        cat "$WORK/health.out" >&2
        server_died "health check did not pass within ${START_TIMEOUT}s ($attempts attempts)"
    }
    sleep 1
done
log "health check passed (attempt $attempts): $(tr '\n' ' ' <"$WORK/health.out" | cut -c1-200)"

uid_line=$(awk '/^Uid:/ { print $2 }' "/proc/$SERVER_PID/status" 2>/dev/null || true)
[[ $uid_line == "$RUN_UID" ]] || die "server runs as uid '$uid_line', expected $RUN_UID"

log "one Plan call: freepush plan --server http://127.0.0.1:$PORT"
plan_start=$SECONDS
if ! timeout "$PLAN_TIMEOUT" chroot --userspec="$RUN_UID:$RUN_GID" --groups="$RUN_GID" "$ROOTFS" \
    /usr/bin/env -i -C "${IMG_WORKDIR:-/}" "${CONTAINER_ENV[@]}" \
    freepush plan --server "http://127.0.0.1:$PORT" >"$WORK/plan.json" 2>"$WORK/plan.err"; then
    echo "---- freepush plan stderr ----" >&2
    tail -n 30 "$WORK/plan.err" >&2
    server_died "the Plan call failed or timed out (${PLAN_TIMEOUT}s)"
fi
[[ -s $WORK/plan.json ]] || server_died "freepush plan printed nothing"
if command -v python3 >/dev/null 2>&1; then
    python3 -c 'import json, sys; json.load(open(sys.argv[1]))' "$WORK/plan.json" 2>"$WORK/plan.jsonerr" ||
        server_died "freepush plan did not print JSON: $(head -c 300 "$WORK/plan.json")"
fi
log "Plan OK in $((SECONDS - plan_start))s: $(tr -d '\n' <"$WORK/plan.json" | cut -c1-100)..."

# Not part of the pass/fail verdict: the metrics endpoint and a clean stop.
if command -v python3 >/dev/null 2>&1; then
    if metrics=$(timeout 10 python3 -c 'import sys, urllib.request
print(len(urllib.request.urlopen(sys.argv[1], timeout=5).read().splitlines()))' \
        "http://127.0.0.1:$MPORT/metrics" 2>/dev/null); then
        log "metrics endpoint: $metrics lines"
    else
        log "WARNING: no answer from the metrics endpoint http://127.0.0.1:$MPORT/metrics"
    fi
fi

log "stopping the server with SIGTERM"
kill -TERM "$SERVER_PID"
stop_deadline=$((SECONDS + 20))
while kill -0 "$SERVER_PID" 2>/dev/null && ((SECONDS < stop_deadline)); do sleep 0.2; done
if kill -0 "$SERVER_PID" 2>/dev/null; then
    log "WARNING: server still running 20s after SIGTERM; killing it"
else
    set +e
    wait "$SERVER_PID"
    stop_rc=$?
    set -e
    SERVER_PID=""
    if ((stop_rc == 0)); then
        log "server shut down cleanly"
    else
        log "WARNING: server exited with status $stop_rc after SIGTERM"
    fi
fi

log "PASS: image from docker/Dockerfile ($([[ $FULL == 1 ]] && echo "default multi-stage target" || echo runtime-prebuilt)) serves: health check and Plan OK ($((SECONDS - SCRIPT_START))s)"
