#!/usr/bin/env bash
#! Sets up a fresh machine (scripts/setup.sh) and runs `geoloc demo` on the built-in synthetic area.
set -euo pipefail
cd "$(dirname "$0")/.."
./scripts/setup.sh
cargo build --release -p geoloc -p geoloc-services
./target/release/geoloc demo "$@"
