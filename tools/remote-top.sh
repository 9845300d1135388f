#!/bin/bash
# The live view from another "host": two network namespaces joined by a veth pair, each with
# its own /dev/shm and /tmp (tools/netns.sh). Host A runs the loop (`launch run`) and
# iceoryx2's zenoh tunnel; host B runs the tunnel and `launch top`. Prints host B's measure
# of the status service (`launch top --probe-s`) and the run's misses.
#
# usage: tools/remote-top.sh TUNNEL_BINARY [SECONDS] [--no-tunnel]
#   TUNNEL_BINARY: iox2-link-tunnel-zenoh (`cargo install
#   iceoryx2-integrations-zenoh-link-tunnel-cli --version 0.10.0`), or target/release/nmpc-link-udp
#   (iceoryx2's tunnel over the workspace's UDP carrier)
# Needs root, the workspace built (`cargo build --release --workspace --bins`).
set -euo pipefail
cd "$(dirname "$0")/.."
TUN=$(realpath "$1"); SECS=${2:-10}; MODE=${3:-}
LAUNCH=$(realpath target/release/launch)
NET="$(realpath tools/netns.sh)"
OUT=$(mktemp -d /var/tmp/nmpc-remote.XXXXXX)
ID=remote$$
"$NET" up >/dev/null
trap '"$NET" down >/dev/null 2>&1 || true' EXIT
"$NET" run hA "$LAUNCH" run --duration $((SECS + 4)) --no-plots --no-record --run-id $ID --out "$OUT" \
    >"$OUT/run.out" 2>"$OUT/run.err" &
RUN=$!
# The run's iceoryx2 config (its prefix) is in $OUT/config: the tunnel reads ./config/iceoryx2.toml.
for _ in $(seq 100); do [ -f "$OUT/config/iceoryx2.toml" ] && break; sleep 0.05; done
if [ "$MODE" != --no-tunnel ]; then
    if [ "$(basename "$TUN")" = nmpc-link-udp ]; then
        TA=(--run $ID --bind 10.77.0.1:7447 --peer 10.77.0.2:7447); TB=(--run $ID --bind 10.77.0.2:7447 --peer 10.77.0.1:7447)
    else
        TA=(--poll 10 --allow "$ID/status"); TB=("${TA[@]}")
    fi
    (cd "$OUT" && exec "$NET" run hA "$TUN" "${TA[@]}") >"$OUT/tunA.log" 2>&1 &
    (cd "$OUT" && exec "$NET" run hB "$TUN" "${TB[@]}") >"$OUT/tunB.log" 2>&1 &
    sleep 2
    "$NET" run hB "$LAUNCH" top $ID --probe-s "$SECS" --wait-ms 5000 | tee "$OUT/probe.json"
    "$NET" run hB "$LAUNCH" top $ID --once --wait-ms 2000 >"$OUT/remote-once.txt" || true
fi
wait $RUN || true
tail -2 "$OUT/run.out"
echo "outputs: $OUT"
