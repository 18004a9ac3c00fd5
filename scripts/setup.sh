#!/usr/bin/env bash
#! Sets up a fresh Debian/Ubuntu machine for geoloc: system packages and a project-local ONNX Runtime.
# Idempotent: re-running it only installs what is missing.
set -euo pipefail
cd "$(dirname "$0")/.."

SUDO=""
if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi

# munge, slurmctld, slurmd, slurm-client: the real single-node Slurm cluster of tests/slurm.rs
# (deploy/slurm/cluster.sh starts it in a state folder; nothing is enabled system-wide); systemd: its
# systemd-analyze verifies the Jetson unit (tests/jetson.rs); g++: PX4's EKF2 compiled from
# ../shared/autopilot for tests/px4_ekf2.rs (tests/ekf2/build.rs).
need_pkgs=()
for p in libopencv-dev clang libclang-dev libgdal-dev pkg-config g++ socat munge slurmctld slurmd slurm-client systemd; do
  dpkg -s "$p" >/dev/null 2>&1 || need_pkgs+=("$p")
done
if [ ${#need_pkgs[@]} -gt 0 ]; then
  echo "setup: installing system packages: ${need_pkgs[*]}"
  $SUDO apt-get update -q
  # Do not let the packages start system daemons (munged, slurmctld, slurmd): the tests start their own
  # in a folder, and an init script failing without a config would abort the install. A temporary
  # policy-rc.d ("deny") only where the machine has none.
  policy=/usr/sbin/policy-rc.d
  own_policy=0
  if [ ! -e "$policy" ]; then
    printf '#!/bin/sh\nexit 101\n' | $SUDO tee "$policy" >/dev/null && $SUDO chmod 755 "$policy" && own_policy=1
  fi
  rc=0
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -q --no-install-recommends "${need_pkgs[@]}" || rc=$?
  if [ "$own_policy" = 1 ]; then $SUDO rm -f "$policy"; fi
  [ "$rc" -eq 0 ] || { echo "setup: apt-get install failed ($rc)" >&2; exit "$rc"; }
fi

# ONNX Runtime shared library, from the PyPI wheel, into a project-local virtualenv (.venv).
ORT_VERSION="${GEOLOC_ORT_VERSION:-1.31.1}"
if [ ! -x .venv/bin/python ]; then
  python3 -m venv .venv
fi
if ! .venv/bin/python -c "import onnxruntime, sys; sys.exit(0 if onnxruntime.__version__ == '$ORT_VERSION' else 1)" 2>/dev/null; then
  echo "setup: installing onnxruntime==$ORT_VERSION into .venv"
  .venv/bin/pip install -q "onnxruntime==$ORT_VERSION"
fi
lib=$(find .venv/lib -path '*onnxruntime/capi/libonnxruntime.so*' -type f | head -n 1)
if [ -z "$lib" ]; then
  echo "setup: libonnxruntime.so not found inside .venv after install" >&2
  exit 1
fi
echo "setup: ONNX Runtime library: $lib"

# pymavlink (with pyserial for serial ports): the real MAVLink peer (the autopilot side) of the mavlink
# bridge's tests, in the same .venv.
PYMAVLINK_VERSION="${GEOLOC_PYMAVLINK_VERSION:-2.4.50}"
if ! .venv/bin/python -c "import pymavlink, serial, importlib.metadata as m, sys; sys.exit(0 if m.version('pymavlink') == '$PYMAVLINK_VERSION' else 1)" 2>/dev/null; then
  echo "setup: installing pymavlink==$PYMAVLINK_VERSION and pyserial into .venv"
  .venv/bin/pip install -q "pymavlink==$PYMAVLINK_VERSION" "pyserial==3.5"
fi

# pynmea2 and pyubx2: independent NMEA 0183 and u-blox UBX decoders, the flight-controller side of
# the GPS emulation's tests (tests/gnss_peer.py).
PYNMEA2_VERSION="${GEOLOC_PYNMEA2_VERSION:-1.19.0}"
PYUBX2_VERSION="${GEOLOC_PYUBX2_VERSION:-1.4.0}"
if ! .venv/bin/python -c "import pynmea2, pyubx2, importlib.metadata as m, sys; sys.exit(0 if m.version('pynmea2') == '$PYNMEA2_VERSION' and m.version('pyubx2') == '$PYUBX2_VERSION' else 1)" 2>/dev/null; then
  echo "setup: installing pynmea2==$PYNMEA2_VERSION and pyubx2==$PYUBX2_VERSION into .venv"
  .venv/bin/pip install -q "pynmea2==$PYNMEA2_VERSION" "pyubx2==$PYUBX2_VERSION"
fi

# The Kubernetes API models (official Python client) and PyYAML: deploy/k8s/validate.py checks the
# build's Job manifests against them without a cluster.
K8S_CLIENT_VERSION="${GEOLOC_K8S_CLIENT_VERSION:-31.0.0}"
if ! .venv/bin/python -c "import yaml, importlib.metadata as m, sys; sys.exit(0 if m.version('kubernetes') == '$K8S_CLIENT_VERSION' else 1)" 2>/dev/null; then
  echo "setup: installing the kubernetes client $K8S_CLIENT_VERSION and PyYAML into .venv"
  .venv/bin/pip install -q "kubernetes==$K8S_CLIENT_VERSION" "PyYAML==6.0.2"
fi

# cargo-nextest, for the test suite only (`setup.sh --tests`, run by scripts/test.sh): one process per
# test, two at a time, the timing-sensitive tests alone (.config/nextest.toml). Built from crates.io
# with its own lock file when the machine has none.
# Debian's Chromium, for the browser tests of the report (tests/report.rs), also only with --tests.
if [ "${1:-}" = "--tests" ] && ! dpkg -s chromium >/dev/null 2>&1; then
  echo "setup: installing chromium (headless browser of the report tests)"
  $SUDO apt-get update -q
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -q --no-install-recommends chromium
fi
NEXTEST_VERSION="${GEOLOC_NEXTEST_VERSION:-0.9.143}"
if [ "${1:-}" = "--tests" ] && ! cargo nextest --version >/dev/null 2>&1; then
  echo "setup: installing cargo-nextest $NEXTEST_VERSION (cargo install, a few minutes)"
  cargo install --locked cargo-nextest --version "$NEXTEST_VERSION"
fi
