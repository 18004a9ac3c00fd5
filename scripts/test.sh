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
# One test at a time: the pipeline tests time stages (hang detection, frame timeouts) and must not
# share the 2 cores with a database build of another test.
cargo test --workspace -- --test-threads 1
