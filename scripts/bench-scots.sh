#!/bin/bash
# ddabs against SCOTS v0.2 on SCOTS's own examples, side by side in one call (docs/benchmarks.md,
# issue 28 item 5): SCOTS's DC-DC safety example against `examples/dcdc-scots-model.toml` and its
# vehicle reach-avoid example against `examples/vehicle-scots-model.toml`, each pair run one after
# the other RUNS times (default 5), with /usr/bin/time's wall seconds and peak memory (kB) per run,
# then the checks: the DC-DC controllers byte for byte, and the vehicle's winning cells (SCOTS's
# "Winning domain size" and its controller's cells against ddabs's).
#
# SCOTS is built here, outside the repository, from its sources: SCOTS=/path/to/SCOTSv0.2 (the
# public mirror 1vanan/SCOTSv0.2 at Rungger's last commit c2e5cce, before the mirror's own changes
# to src/ and to the vehicle example), with `-include limits` for a current g++.
# Build ddabs first: cargo build --release (BIN=... picks another ddabs binary).
set -euo pipefail
here=$(cd "$(dirname "$0")/.." && pwd)
target=${CARGO_TARGET_DIR:-$here/target}
B=${BIN:-$target/release/ddabs}
S=${SCOTS:?set SCOTS to a SCOTS v0.2 source tree}
RUNS=${1:-5}
W=$(mktemp -d /tmp/ddabs-scots-XXXXXX)
trap 'rm -rf "$W"' EXIT
for ex in dcdc vehicle; do
  mkdir -p "$W/scots-$ex"
  g++ -std=c++11 -O3 -DNDEBUG -include limits -I"$S/src" -I"$S/utils" \
    "$S/examples/$ex/$ex.cc" -o "$W/scots-$ex/$ex"
done
# one run: "<wall s> <peak kB>"
timed() { /usr/bin/time -q -f "%e %M" -o "$W/time" "$@" > "$W/last.log" 2>&1 || true; tail -1 "$W/time"; }
for ex in dcdc vehicle; do
  for i in $(seq "$RUNS"); do
    echo "scots $ex $(cd "$W/scots-$ex" && timed "./$ex")" | tee -a "$W/runs"
    rm -rf "$W/ddabs-$ex"
    echo "ddabs $ex $(timed "$B" run "$here/examples/$ex-scots-model.toml" --record none --out "$W/ddabs-$ex")" | tee -a "$W/runs"
  done
done
# per tool and example: the median and the best wall time, the median peak memory
python3 - "$W/runs" <<'PY'
import statistics, sys
runs = {}
for line in open(sys.argv[1]):
    tool, ex, wall, kb = line.split()
    runs.setdefault((ex, tool), []).append((float(wall), int(kb)))
for (ex, tool), r in sorted(runs.items()):
    w = [x[0] for x in r]
    print(f"{ex} {tool}: median {statistics.median(w):.2f} s, best {min(w):.2f} s, "
          f"{statistics.median(x[1] for x in r) / 1024:.0f} MB, {len(r)} runs")
PY
cells() { sed -n '/^#BEGIN/,/^#END/p' "$1" | sed '1d;$d' | awk '{print $1}'; }
if cmp -s "$W/scots-dcdc/controller.scs" "$W/ddabs-dcdc/controller.scs"; then
  echo "dcdc controller.scs: byte-identical"
else
  echo "dcdc controller.scs: DIFFERENT"
  exit 1
fi
(cd "$W/scots-vehicle" && ./vehicle > "$W/vehicle.log" 2>&1 || true)
scots_win=$(sed -n 's/^Winning domain size: //p' "$W/vehicle.log")
ddabs_win=$(python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['winning_cells_outside_target'])" "$W/ddabs-vehicle/summary.json")
if [ "$scots_win" = "$ddabs_win" ] && cmp -s <(cells "$W/scots-vehicle/controller.scs") <(cells "$W/ddabs-vehicle/controller.scs"); then
  echo "vehicle winning cells: the same $scots_win cells"
else
  echo "vehicle winning cells: DIFFERENT (SCOTS $scots_win, ddabs $ddabs_win)"
  exit 1
fi
