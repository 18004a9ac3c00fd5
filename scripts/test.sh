#!/usr/bin/env bash
#! Sets up a fresh machine (scripts/setup.sh) and runs every check: fmt, clippy, build, all tests.
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh --tests
export CARGO_TERM_COLOR=never
cargo fmt --all -- --check
# The build's artefacts are kept between runs, as CI systems keep target/: a fresh clone reuses the
# compiled dependencies, and cargo's own fingerprints decide what is rebuilt (the workspace's crates
# of a new checkout always are). GEOLOC_TEST_TARGET names the folder (GEOLOC_TEST_TARGET=target:
# the checkout's own); CARGO_TARGET_DIR, when set, wins. Past 16 GB the folder starts over.
if [ -z "${CARGO_TARGET_DIR:-}" ]; then
  cache_dir=${GEOLOC_TEST_CACHE:-${XDG_CACHE_HOME:-${HOME:-/tmp}/.cache}/geoloc-tests}
  export CARGO_TARGET_DIR=${GEOLOC_TEST_TARGET:-$cache_dir/target}
  if [ -d "$CARGO_TARGET_DIR" ] && [ "$(du -sm "$CARGO_TARGET_DIR" | cut -f1)" -gt 16384 ]; then
    echo "test: $CARGO_TARGET_DIR holds over 16 GB; starting it over" >&2
    rm -rf "$CARGO_TARGET_DIR"
  fi
  echo "test: building in $CARGO_TARGET_DIR (kept between runs; GEOLOC_TEST_TARGET=target to build here)"
fi
# Clippy and the build are one compilation: clippy-driver compiles the workspace's own crates (with
# its lints, every warning an error) as cargo clippy would, and produces the binaries and test
# binaries the tests run; dependencies are compiled once, by rustc. (A separate `cargo clippy` would
# compile every dependency a second time, in check mode: 4 of CI's minutes.) CLIPPY_ARGS is the
# form cargo-clippy itself passes its arguments in.
export RUSTC_WORKSPACE_WRAPPER="$(rustc --print sysroot)/bin/clippy-driver"
export CLIPPY_ARGS="-D__CLIPPY_HACKERY__warnings__CLIPPY_HACKERY__"
[ -x "$RUSTC_WORKSPACE_WRAPPER" ] || { echo "test: clippy-driver not found at $RUSTC_WORKSPACE_WRAPPER (rustup component add clippy)" >&2; exit 1; }
cargo build --workspace --all-targets
# Two tests at a time, the ones that time a running pipeline alone (.config/nextest.toml); each test in
# its own process. Databases the tests only read are built once per run (tests/lib.rs once_per_run),
# the real-photo database once per change of its inputs (cached_db, in ~/.cache/geoloc-tests).
cargo nextest run --workspace --no-fail-fast
