#!/usr/bin/env bash
# Tests of the Python client against the real server binary.
#
# Creates (or reuses) a virtualenv at <repo>/target/python-venv, installs the
# package from client/python (non-editable: the gRPC stubs are generated from
# proto/ by the build), pytest and grpcio-tools, then runs the tests, which
# start `freepush-server serve` themselves. The server binary is
# $FREEPUSH_SERVER_BIN, else <repo>/target/release/freepush-server (build it
# first: cargo build --release -p freepush-server). Extra arguments go to
# pytest. Exits with pytest's status; its summary line is the last output.
set -euo pipefail

here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
repo=$(cd "$here/../.." && pwd)
venv="$repo/target/python-venv"
python=${PYTHON:-python3}

log() { printf '==> %s\n' "$*" >&2; }

have_venv() {
  # Debian's python3 has the venv module but needs python3-venv for ensurepip.
  "$python" -m venv --help >/dev/null 2>&1 && "$python" -c 'import ensurepip' >/dev/null 2>&1
}

if ! command -v "$python" >/dev/null 2>&1; then
  echo "run_tests.sh: $python not found" >&2
  exit 1
fi

if ! "$venv/bin/python" -c 'import sys; sys.exit(sys.version_info < (3, 10))' >/dev/null 2>&1; then
  if ! have_venv; then
    version=$("$python" -c 'import sys; print(f"{sys.version_info[0]}.{sys.version_info[1]}")')
    log "installing python3-venv (python$version-venv) with apt-get"
    sudo=""
    [ "$(id -u)" -eq 0 ] || sudo="sudo"
    $sudo apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq python3-venv "python$version-venv" \
      || DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq python3-venv
  fi
  log "creating the virtualenv $venv"
  rm -rf "$venv"
  mkdir -p "$(dirname "$venv")"
  "$python" -m venv "$venv"
fi

log "installing the freepush package from client/python, pytest and grpcio-tools"
export PIP_DISABLE_PIP_VERSION_CHECK=1
# pip always rebuilds a local directory, so the stubs follow the current proto.
"$venv/bin/python" -m pip install -q "$here" "pytest>=7" "grpcio-tools>=1.62"

cd "$here"
log "pytest"
set +e
"$venv/bin/python" -m pytest -p no:cacheprovider "$@"
status=$?
set -e
exit "$status"
