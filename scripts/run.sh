#!/usr/bin/env bash
# The main job: set up (first run only), build, and run the whole pipeline on
# the embedded default config. Extra arguments go to `vpdd run`.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash scripts/setup.sh
cargo build --release --locked -p vpdd-cli
# libtorch on every core: on an idle 2-core machine two threads make the tiny
# training steps 1.4-1.8x faster than one (BENCHMARKS.md); the simulators wait
# while the policy decides, so evaluation gains too.
exec target/release/vpdd run "$@"
