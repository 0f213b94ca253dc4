#!/bin/bash
# The pipeline and the bus against the floor (docs/benchmarks.md, issue 13 item 7): wall seconds of
# the bare simulation (sim_bench), `ddabs run --in-process`, `ddabs run`, `ddabs run --sim-on-bus`
# and coordinator + `ddabs sim` + `ddabs worker` as separate processes on `examples/dcdc.toml`
# (override with CONFIG=...), all with --record none, then how many runs gave each output hash
# (every run the same: one line per output file with the count 4).
#
# Build first: cargo build --release && cargo build --release -p ddabs-sim-adapters --examples
# BIN=... picks another ddabs binary (to compare two builds back to back).
set -euo pipefail
here=$(cd "$(dirname "$0")/.." && pwd)
target=${CARGO_TARGET_DIR:-$here/target}
B=${BIN:-$target/release/ddabs}
SB=$target/release/examples/sim_bench
C=${CONFIG:-$here/examples/dcdc.toml}
W=$(mktemp -d /tmp/ddabs-bench-XXXXXX)
trap 'kill $(jobs -p) 2>/dev/null || true; rm -rf "$W"' EXIT
secs() { local s e; s=$(date +%s.%N); "$@" > "$W/last.log" 2>&1; e=$(date +%s.%N); echo "$e - $s" | bc; }
echo "floor $(secs "$SB")"
echo "in-process $(secs "$B" run "$C" --out "$W/a" --record none --in-process)"
echo "run $(secs "$B" run "$C" --out "$W/b" --record none)"
echo "sim-on-bus $(secs "$B" run "$C" --out "$W/c" --record none --sim-on-bus)"
P=$((20000 + RANDOM % 20000))
s=$(date +%s.%N)
"$B" coordinator "$C" --listen "tcp/127.0.0.1:$P" --out "$W/d" --record none > "$W/coord.log" 2>&1 &
coord=$!
"$B" sim "$(sed -n 's/^simulator *= *"\([^"]*\)".*/\1/p' "$C" | head -1)" --connect "tcp/127.0.0.1:$P" > "$W/sim.log" 2>&1 &
"$B" worker --connect "tcp/127.0.0.1:$P" > "$W/worker.log" 2>&1 &
wait "$coord"
e=$(date +%s.%N)
echo "separate $(echo "$e - $s" | bc)"
sha256sum "$W"/*/controller.scs "$W"/*/abstraction.bin | awk '{print $1}' | sort | uniq -c
