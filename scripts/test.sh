#!/usr/bin/env bash
#! Sets up a fresh machine (scripts/setup.sh) and runs every check: fmt, clippy, build, all tests.
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh
export CARGO_TERM_COLOR=never
cargo fmt --all -- --check
cargo clippy --workspace --all-targets -- -D warnings
# The end-to-end tests run the geoloc binary, so build it first.
cargo build --workspace
cargo test --workspace
