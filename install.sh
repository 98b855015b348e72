#!/usr/bin/env bash
# Sets up octodiff from nothing on Debian 12 / Python 3.11: system packages, then .venv at the
# repo root with the project installed in it (editable, so the checkout is what runs).
#   ./install.sh         runtime only
#   ./install.sh --dev   plus the test and benchmark tools (pytest, hypothesis, octomap-python)
set -euo pipefail
cd "$(dirname "$0")"

extras=""
[ "${1:-}" = "--dev" ] && extras="[dev]"

# open3d needs libusb and libgomp at import time; venv needs python3-venv on Debian.
sys_pkgs=(libusb-1.0-0 libgomp1 python3-venv python3-pip)
# the tests make certificates (openssl) and read socket counters (ss, from iproute2)
[ -n "$extras" ] && sys_pkgs+=(openssl iproute2)
missing=()
for p in "${sys_pkgs[@]}"; do
    dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
    sudo=""
    [ "$(id -u)" -ne 0 ] && sudo="sudo"
    echo "installing system packages: ${missing[*]}" >&2
    $sudo apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq "${missing[@]}" >/dev/null
fi

python=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$python" -m venv .venv
log=.venv/install.log
echo "installing octodiff${extras} into .venv (log: $log)" >&2
if ! { .venv/bin/python -m pip install --disable-pip-version-check --upgrade pip &&
       .venv/bin/python -m pip install --disable-pip-version-check -e ".${extras}"; } >"$log" 2>&1
then
    tail -n 40 "$log" >&2
    echo "install failed; the whole log is in $log" >&2
    exit 1
fi
echo "octodiff installed in $(pwd)/.venv" >&2
