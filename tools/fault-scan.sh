#!/bin/sh
# Which shipped fault plans an arm recovers from, over a grid of the law's horizon and the
# integral estimator's pole: a scan in simulation (deterministic, a few seconds a cell).
#
#   tools/fault-scan.sh ARM.toml [HORIZONS_S] [POLES_PER_S]
#   tools/fault-scan.sh models/panda-tracking.toml "0.02 0.05 0.08 0.12" "20 40 200"
#
# For each cell: the file with `horizon_s` and `pole_per_s` replaced (its URDF path made
# absolute), the largest tracking error of a run without faults over the scenario's window,
# and for each plan the recovery time in ms, or "lost". Needs ./target/release/launch
# (cargo build --release) and python3. Exit 2 on a bad argument.
set -eu
if [ $# -lt 1 ] || [ ! -f "$1" ]; then
    echo "usage: $0 ARM.toml [HORIZONS_S] [POLES_PER_S]  (ARM.toml: an arm scenario file)" >&2
    exit 2
fi
file=$1
horizons=${2:-"0.02 0.05 0.08 0.12"}
poles=${3:-"20 40 200"}
plans="controller-kill observer-kill observer-stop plant-stop controller-delay observer-drop"
launch=./target/release/launch
[ -x "$launch" ] || { echo "$0: $launch missing: run cargo build --release" >&2; exit 2; }
dir=$(cd "$(dirname "$file")" && pwd)
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
printf '%-9s %-8s %-12s' horizon pole track_max
for p in $plans; do printf ' %-16s' "$p"; done
echo
for h in $horizons; do
    for pole in $poles; do
        sed -e "s|^horizon_s = .*|horizon_s = $h|" -e "s|^pole_per_s = .*|pole_per_s = $pole|" \
            -e "s|^urdf = \"\([^/][^\"]*\)\"|urdf = \"$dir/\1\"|" "$file" > "$tmp/arm.toml"
        "$launch" simulate --scenario "$tmp/arm.toml" --no-plots --out "$tmp/clean" >/dev/null 2>&1 || true
        track=$(python3 -c 'import json,sys; r=json.load(open(sys.argv[1])); print("%.2e" % max(r["tracking_error"]["max_rad"]))' "$tmp/clean/report.json" 2>/dev/null || echo "?")
        printf '%-9s %-8s %-12s' "$h" "$pole" "$track"
        for p in $plans; do
            rm -rf "$tmp/f"
            "$launch" simulate --scenario "$tmp/arm.toml" --faults "$p" --duration 3 --no-plots --out "$tmp/f" >/dev/null 2>&1 || true
            cell=$(python3 -c 'import json,sys; f=json.load(open(sys.argv[1]))["faults"]["faults"][0]; print("%.0f ms" % (1e3*f["recovery_s"]) if f["recovered"] else "lost")' "$tmp/f/report.json" 2>/dev/null || echo "?")
            printf ' %-16s' "$cell"
        done
        echo
        rm -rf "$tmp/clean"
    done
done
