#!/usr/bin/env bash
# The official VPDD code (github.com/tinnerhrhe/VPDD) at its Meta-World
# configuration against vpdd's `paper` preset: random weights, one thread each,
# the same libtorch (the PyPI torch in .venv), interleaved for ROUNDS rounds;
# then the Markdown table of medians over the rounds, with peak RSS.
#
#   scripts/bench_official.sh OFFICIAL_CHECKOUT
#
# The official side is python/bench_official.py (see its --help for what the
# official code needs installed in .venv: einops and a transformers 4.x);
# `python/bench_official.py --official DIR --check` is a quick first test.
# vpdd's side is `vpdd bench denoisers --presets paper --precisions f32`.
#
# Environment (defaults in brackets):
#   ROUNDS [5]            interleaved rounds; the table gives medians over them
#   REPEATS [5]           timed repeats after a warm-up, within every measurement
#   THREADS [1]           libtorch threads on both sides
#   LATENCY_STEPS [1,11]  vpdd's per-action latency is taken at these two K; one
#                         reverse step is the difference over the steps between
#   ACT_CLASSES [48]      the official action bins (python/bench_official.py --act-classes)
#   OUT [target/bench-official/<date>]   where every JSON, log and the table go
#   VPDD [target/release/vpdd]    PYTHON [.venv/bin/python]
#
# Expect several minutes a round at one thread (the official pre-training step on
# 4 sequences alone is tens of seconds; an estimate, not measured here).
#
# A round is 3 slots, each one official and one vpdd process, the order
# alternating between rounds so that a slow drift of the machine weighs on both:
#   reverse   official reverse-step-b1           vpdd --batch paper=1 --latency-steps LATENCY_STEPS
#   pretrain2 official pretrain-step-2           vpdd --batch paper=2
#   batch4    official pretrain-step-4,          vpdd --batch paper=4 (its p_θ1 and p_θ2 train
#             finetune-step-4                         steps both run at the --batch)
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"

die() { echo "bench_official: $*" >&2; exit 1; }
[[ $# -eq 1 ]] || die "usage: scripts/bench_official.sh OFFICIAL_CHECKOUT (a checkout of github.com/tinnerhrhe/VPDD)"
# Paths given are the caller's, so they are resolved before moving to the repository.
official="$(cd "$1" 2>/dev/null && pwd)" || die "$1: no such directory (expected a checkout of github.com/tinnerhrhe/VPDD)"
ROUNDS="${ROUNDS:-5}"
REPEATS="${REPEATS:-5}"
THREADS="${THREADS:-1}"
LATENCY_STEPS="${LATENCY_STEPS:-1,11}"
ACT_CLASSES="${ACT_CLASSES:-48}"
OUT="$(realpath -m "${OUT:-$root/target/bench-official/$(date +%Y%m%d-%H%M%S)}")"
VPDD="$(realpath -m "${VPDD:-$root/target/release/vpdd}")"
PYTHON="$(realpath -ms "${PYTHON:-$root/.venv/bin/python}")"  # -s: a venv's python is a link to keep
cd "$root"

[[ -x "$VPDD" ]] || die "$VPDD: not built (cargo build --release --locked -p vpdd-cli)"
[[ -x "$PYTHON" ]] || die "$PYTHON: no Python (bash scripts/setup.sh makes .venv)"
[[ "$LATENCY_STEPS" =~ ^[0-9]+,[0-9]+$ ]] || die "LATENCY_STEPS=$LATENCY_STEPS: expected two step counts, LO,HI"
IFS=, read -r steps_lo steps_hi <<<"$LATENCY_STEPS"
(( steps_hi > steps_lo )) || die "LATENCY_STEPS=$LATENCY_STEPS: the second must be larger"
time_v=/usr/bin/time
[[ -x "$time_v" ]] || die "$time_v is needed for vpdd's peak RSS (apt-get install time)"

# Both sides allocate as vpdd's binary does at start-up (mallopt in
# crates/cli/src/main.rs): page faults are very expensive on small VMs
# (docs/ARCHITECTURE.md, "The allocator"). A CPU comparison: no CUDA in either.
export MALLOC_MMAP_THRESHOLD_=33554432 MALLOC_TRIM_THRESHOLD_=2147483647
export OMP_NUM_THREADS="$THREADS" MKL_NUM_THREADS="$THREADS" CUDA_VISIBLE_DEVICES=""
mkdir -p "$OUT"

# The official measurements of a slot, by name (python/bench_official.py --measurements).
official_measurements() {
  case "$1" in
    reverse) echo reverse-step-b1 ;;
    pretrain2) echo pretrain-step-2 ;;
    batch4) echo pretrain-step-4,finetune-step-4 ;;
  esac
}

# vpdd's bench flags for a slot: the pre-training batch (p_θ2's train step runs
# at it too) and the reverse steps of its per-action latency.
vpdd_flags() {
  case "$1" in
    reverse) echo "--batch paper=1 --latency-steps $LATENCY_STEPS" ;;
    pretrain2) echo "--batch paper=2 --latency-steps 1" ;;
    batch4) echo "--batch paper=4 --latency-steps 1" ;;
  esac
}

# Runs a command with its output to a log; on failure shows the log's end and stops.
logged() {
  local log="$1"
  shift
  if ! "$@" >"$log" 2>&1; then
    tail -n 40 "$log" >&2
    die "failed: $* (whole log: $log)"
  fi
}

run_official() { # slot, tag
  logged "$OUT/official-$2.log" "$PYTHON" python/bench_official.py --official "$official" \
    --threads "$THREADS" --repeats "$REPEATS" --act-classes "$ACT_CLASSES" \
    --measurements "$(official_measurements "$1")" --json "$OUT/official-$2.json"
}

run_vpdd() { # slot, tag
  # shellcheck disable=SC2046 # the flags are words
  logged "$OUT/vpdd-$2.log" "$time_v" -v -o "$OUT/vpdd-$2.time" "$VPDD" --threads "$THREADS" \
    bench denoisers --presets paper --precisions f32 --repeats "$REPEATS" --decision-batch 1 \
    --set device=cpu $(vpdd_flags "$1") --json "$OUT/vpdd-$2.json"
}

echo "bench_official: $ROUNDS rounds of 3 slots, $REPEATS repeats, $THREADS thread(s); output in $OUT" >&2
for round in $(seq 1 "$ROUNDS"); do
  for slot in reverse pretrain2 batch4; do
    tag="r$round-$slot"
    echo "bench_official: round $round/$ROUNDS, $slot" >&2
    if (( round % 2 )); then
      run_official "$slot" "$tag"
      run_vpdd "$slot" "$tag"
    else
      run_vpdd "$slot" "$tag"
      run_official "$slot" "$tag"
    fi
  done
done

# The libtorch each side loaded, to be seen to be one.
{
  echo "vpdd: $(ldd "$VPDD" 2>/dev/null | awk '/libtorch_cpu/ {print $3}')"
  echo "python: $("$PYTHON" -c 'import torch, pathlib; print(pathlib.Path(torch.__file__).parent / "lib" / "libtorch_cpu.so", torch.__version__)')"
} >"$OUT/libtorch.txt"

"$PYTHON" - "$OUT" "$steps_lo" "$steps_hi" "$ROUNDS" "$REPEATS" "$THREADS" <<'EOF' | tee "$OUT/table.md"
"""The table from the JSON of every round: medians over the rounds."""
import json
import re
import sys
from pathlib import Path

out, lo, hi, rounds, repeats, threads = Path(sys.argv[1]), *map(int, sys.argv[2:])


def median(values):  # the upper median, as both benches take it
    return sorted(values)[len(values) // 2]


def official(tag, name):
    report = json.loads((out / f"official-{tag}.json").read_text(encoding="utf-8"))
    m = next(m for m in report["measurements"] if m["name"] == name)
    return m["median_ms"], m["peak_rss_kib"], report


def vpdd_figure(tag, what):
    figures = json.loads((out / f"vpdd-{tag}.json").read_text(encoding="utf-8"))  # "p_θ1 …"
    found = [f["median"] for f in figures if f["preset"] == "paper" and f["precision"] == "f32" and f["what"] == what]
    if not found:
        sys.exit(f"bench_official: vpdd-{tag}.json has no `{what}` for paper, f32")
    return found[0]


def vpdd_rss_kib(tag):
    text = (out / f"vpdd-{tag}.time").read_text(encoding="utf-8")
    return int(re.search(r"Maximum resident set size \(kbytes\): (\d+)", text).group(1))


def vpdd_reverse_step(tag):
    # Both latencies include one VQ-VAE encoding and the embeddings the steps
    # share; their difference is (hi - lo) reverse steps of both networks and
    # the sampler's bookkeeping.
    at = lambda k: vpdd_figure(tag, f"per-action latency, {k} reverse steps")
    return (at(hi) - at(lo)) / (hi - lo)


ROWS = [
    # work, slot, official measurement, vpdd's time of a tag
    ("one reverse step, batch 1 (both networks + bookkeeping)", "reverse", "reverse-step-b1", vpdd_reverse_step),
    ("pre-training step, 2 sequences", "pretrain2", "pretrain-step-2", lambda tag: vpdd_figure(tag, "p_θ1 train step")),
    ("pre-training step, 4 sequences", "batch4", "pretrain-step-4", lambda tag: vpdd_figure(tag, "p_θ1 train step")),
    ("fine-tuning step, 4 sequences", "batch4", "finetune-step-4", lambda tag: vpdd_figure(tag, "p_θ2 train step")),
]


def ms(v):
    return f"{v / 1e3:.2f} s" if v >= 10_000 else f"{v:.0f} ms"


def gib(kib):
    return f"{kib / 2**20:.2f}"


table, detail, stand_ins, differences = [], [], set(), set()
for work, slot, name, vpdd_time in ROWS:
    o_ms, o_rss, v_ms, v_rss, ratios = [], [], [], [], []
    for r in range(1, rounds + 1):
        tag = f"r{r}-{slot}"
        t, rss, report = official(tag, name)
        stand_ins |= {s["module"] for m in report["measurements"] for s in m.get("stand_ins", [])}
        differences |= set(report["official"].get("configuration_differences", []))
        o_ms.append(t)
        o_rss.append(rss)
        v_ms.append(vpdd_time(tag))
        v_rss.append(vpdd_rss_kib(tag))
        ratios.append(v_ms[-1] / t)
    table.append(
        f"| {work} | {ms(median(o_ms))} | {ms(median(v_ms))} | {median(v_ms) / median(o_ms):.2f} "
        f"({min(ratios):.2f}–{max(ratios):.2f}) | {gib(median(o_rss))} → {gib(median(v_rss))} GiB |"
    )
    detail.append(
        f"| {work} | {' / '.join(ms(v) for v in o_ms)} | {' / '.join(ms(v) for v in v_ms)} | "
        f"{' / '.join(gib(v) for v in o_rss)} → {' / '.join(gib(v) for v in v_rss)} |"
    )

print(f"Official VPDD code (Meta-World configuration) against vpdd's `paper` preset, f32, random weights, "
      f"{threads} thread(s) each, one libtorch; medians of {rounds} interleaved rounds, each the median of "
      f"{repeats} repeats after a warm-up (the ratio's range is over the rounds).\n")
print("| work | official | vpdd | vpdd / official | peak RSS official → vpdd |")
print("|---|---:|---:|---:|---|")
print("\n".join(table))
print("\nEvery round (official / … and vpdd / …, in round order):\n")
print("| work | official | vpdd | peak RSS (GiB) official → vpdd |")
print("|---|---|---|---|")
print("\n".join(detail))
print(f"""
- vpdd's reverse step is (latency at {hi} − latency at {lo} reverse steps) / {hi - lo} at batch 1, which
  leaves out the VQ-VAE encoding and the per-decision embeddings vpdd computes once; the official step is
  one GaussianVideoDiffusion.p_sample, which recomputes everything every step.
- Peak RSS is each process's whole high-water mark (wait4's ru_maxrss on both sides), runtime and libtorch
  included. An official figure is one measurement in its own process; a vpdd process also runs its other
  figures (p_θ1 and p_θ2 train steps at the slot's batch, the sampler), so its RSS is an upper bound on the
  row's, and the last two rows share one vpdd process.
- libtorch: {' ; '.join((out / 'libtorch.txt').read_text(encoding='utf-8').split(chr(10))[:2])}""")
if stand_ins:
    print(f"- Stand-ins on the official side for imports the measured path does not call: {', '.join(sorted(stand_ins))}.")
if differences:
    print(f"- The official checkout's configuration differs from the script's: {'; '.join(sorted(differences))}.")
EOF
