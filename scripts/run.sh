#!/usr/bin/env bash
# The main job: set up (first run only), build, and run the whole pipeline on
# the embedded default config. Extra arguments go to `vpdd run`.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash scripts/setup.sh
cargo build --release --locked -p vpdd-cli
# One libtorch thread: faster than two at the tiny sizes on 2 cores (BENCHMARKS.md),
# and the other core runs the simulators.
exec target/release/vpdd --threads 1 run "$@"
