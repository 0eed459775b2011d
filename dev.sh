#!/usr/bin/env bash
# freepush developer entry point. Installs what it needs when missing.
#   ./dev.sh demo    closed-loop push demo through the gRPC server
#   ./dev.sh test    the whole test suite (format, lints, unit, end-to-end, Python client, container)
#   ./dev.sh check   the fast local tier: format, lints, unit tests (no servers, no container)
#   ./dev.sh bench   closed-loop MPC benchmark (freepush-server bench)
#   ./dev.sh report  regenerate BENCHMARKS.md's measured tables (server/benches/report.py)
set -euo pipefail
cd "$(dirname "$0")"

APT_PACKAGES=(coinor-libipopt-dev g++ cmake pkg-config libclang-dev protobuf-compiler)

log() { printf '\033[1m==> %s\033[0m\n' "$*" >&2; }

ensure_apt() {
  local missing=()
  for p in "${APT_PACKAGES[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
  done
  if [ ${#missing[@]} -gt 0 ]; then
    log "installing Debian packages: ${missing[*]}"
    local sudo=""
    [ "$(id -u)" -eq 0 ] || sudo="sudo"
    $sudo apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq "${missing[@]}"
  fi
}

ensure_rust() {
  if ! command -v cargo >/dev/null 2>&1; then
    [ -x "$HOME/.cargo/bin/cargo" ] && export PATH="$HOME/.cargo/bin:$PATH"
  fi
  if ! command -v cargo >/dev/null 2>&1; then
    log "installing the Rust toolchain with rustup"
    command -v curl >/dev/null 2>&1 || { ensure_apt_one curl; }
    curl --proto '=https' --tlsv1.2 -sSf https://sh.rustup.rs | sh -s -- -y --profile minimal -c rustfmt,clippy
    export PATH="$HOME/.cargo/bin:$PATH"
  fi
  for c in rustfmt clippy; do
    if ! cargo "${c/rustfmt/fmt}" --version >/dev/null 2>&1; then
      command -v rustup >/dev/null 2>&1 && rustup component add "$c"
    fi
  done
}

ensure_apt_one() {
  local sudo=""
  [ "$(id -u)" -eq 0 ] || sudo="sudo"
  $sudo apt-get update -qq && DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq "$@"
}

lint() {
  log "cargo fmt --check"
  cargo fmt --all -- --check
  log "cargo clippy"
  cargo clippy --workspace --all-targets -- -D warnings
}

build_release() {
  log "building release binaries"
  cargo build --release --workspace --bins
}

cmd=${1:-}
shift || true
case "$cmd" in
  demo)
    ensure_apt; ensure_rust; build_release
    log "closed-loop demo (starts a local freepush-server on a free loopback port)"
    exec target/release/freepush demo "$@"
    ;;
  test)
    ensure_apt; ensure_rust; lint
    build_release
    log "container image: docker/verify.sh"
    bash docker/verify.sh
    log "cargo test (release)"
    log_file=$(mktemp)
    trap 'rm -f "$log_file"' EXIT
    rc=0
    # --no-fail-fast: a failing test binary must not hide the results of the
    # ones after it.
    cargo test --release --workspace --no-fail-fast 2>&1 | tee "$log_file" || rc=1
    log "Python client: client/python/run_tests.sh (pytest against the release server)"
    bash client/python/run_tests.sh 2>&1 | tee -a "$log_file" || rc=1
    # One closing line for the whole suite, summed over every test binary
    # and pytest's summary.
    awk '/^test result:/ { for (i = 1; i <= NF; i++) { if ($(i+1) ~ /^passed/) p += $i; if ($(i+1) ~ /^failed/) f += $i; if ($(i+1) ~ /^ignored/) s += $i } }
         /^=+ .*(passed|failed).* in [0-9.]+s/ { for (i = 1; i <= NF; i++) { if ($(i+1) ~ /^passed/) p += $i; if ($(i+1) ~ /^(failed|errors?)/) f += $i; if ($(i+1) ~ /^skipped/) s += $i } }
         END { printf "suite: %d passed, %d failed, %d skipped\n", p, f, s; exit (p == 0 || f > 0) }' "$log_file" || rc=1
    exit $rc
    ;;
  check)
    ensure_apt; ensure_rust; lint
    log "unit tests (release; the end-to-end tests are in ./dev.sh test)"
    cargo test --release --workspace --lib --bins
    ;;
  bench)
    ensure_apt; ensure_rust; build_release
    exec target/release/freepush-server bench "$@"
    ;;
  report)
    ensure_apt; ensure_rust; build_release
    exec python3 server/benches/report.py "$@"
    ;;
  *)
    echo "usage: ./dev.sh demo|test|check|bench|report [args]" >&2
    exit 2
    ;;
esac
