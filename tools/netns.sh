#!/bin/bash
# Two "hosts" hA and hB on one machine: two network namespaces joined by a veth pair
# (10.77.0.1/24 <-> 10.77.0.2/24), each with its own mount namespace in which /dev/shm and /tmp
# are fresh tmpfs mounts (iceoryx2 keeps its shared memory in /dev/shm and its node/service
# files under global.root-path = /tmp/iceoryx2/).
#
# A host's mount namespace is held by one "holder" process (sleep) started with
#   ip netns exec hX unshare -m --propagation private sh -c 'mount -t tmpfs none /dev/shm; mount -t tmpfs none /tmp; exec sleep infinity'
# and every command of that host is started with `nsenter -t HOLDER -m -n`, so all the processes
# of one host share one /dev/shm (a separate `unshare -m` per command would give each command a
# /dev/shm of its own, and a publisher and its tunnel would not see each other).
# `ip netns exec` already makes a slave mount namespace and `unshare --propagation private` makes
# it private, so the tmpfs mounts never propagate back to the root namespace's /dev/shm.
#
# usage:
#   netns.sh up                 create hA, hB, the veth pair and the two holders
#   netns.sh run hA CMD ARGS..  run CMD in host hA (foreground; cwd kept if it exists)
#   netns.sh pid hA             print the holder pid of hA
#   netns.sh status             show namespaces, holders, mounts
#   netns.sh down               kill everything running in hA/hB, delete the namespaces
set -euo pipefail

STATE=${NETNS_STATE:-/tmp/nmpc-netns}
HOSTS="hA hB"

addr_of() { case "$1" in hA) echo 10.77.0.1 ;; hB) echo 10.77.0.2 ;; *) echo "unknown host $1" >&2; exit 2 ;; esac; }
veth_of() { case "$1" in hA) echo vethA ;; hB) echo vethB ;; esac; }

holder_pid() {
    local f="$STATE/$1.holder.pid"
    [[ -s "$f" ]] || { echo "host $1 is not up (no $f)" >&2; exit 1; }
    local pid; pid=$(cat "$f")
    [[ -d /proc/$pid ]] || { echo "holder $pid of $1 is gone" >&2; exit 1; }
    echo "$pid"
}

up() {
    mkdir -p "$STATE"
    for h in $HOSTS; do
        if ip netns list | grep -qw "$h"; then echo "namespace $h exists already; run '$0 down' first" >&2; exit 1; fi
    done
    ip netns add hA
    ip netns add hB
    ip link add vethA netns hA type veth peer name vethB netns hB
    for h in $HOSTS; do
        ip -n "$h" link set lo up
        ip -n "$h" addr add "$(addr_of "$h")/24" dev "$(veth_of "$h")"
        ip -n "$h" link set "$(veth_of "$h")" up
        # zenoh's multicast scouting (224.0.0.224:7446) needs a route for the group
        ip -n "$h" route add 224.0.0.0/4 dev "$(veth_of "$h")"
    done
    for h in $HOSTS; do
        # setsid + redirected fds: the holder must not keep the caller's terminal or pipes.
        setsid ip netns exec "$h" unshare -m --propagation private \
            sh -c 'mount -t tmpfs -o mode=1777 none /dev/shm && mount -t tmpfs -o mode=1777 none /tmp && exec sleep infinity' \
            </dev/null >/dev/null 2>&1 &
        local pid=$!
        echo "$pid" > "$STATE/$h.holder.pid"
        # wait until the holder has exec'ed sleep, i.e. both mounts are in place
        for _ in $(seq 100); do
            [[ "$(cat /proc/$pid/comm 2>/dev/null)" == sleep ]] && break
            sleep 0.05
        done
        [[ "$(cat /proc/$pid/comm 2>/dev/null)" == sleep ]] || { echo "holder of $h did not come up" >&2; exit 1; }
    done
    status
}

run() {
    local h=$1; shift
    local pid; pid=$(holder_pid "$h")
    local wd=$PWD
    exec nsenter -t "$pid" -m -n -- sh -c 'cd "$0" 2>/dev/null || cd /; exec "$@"' "$wd" "$@"
}

status() {
    echo "== namespaces"; ip netns list || true
    for h in $HOSTS; do
        local f="$STATE/$h.holder.pid"
        if [[ -s "$f" && -d /proc/$(cat "$f") ]]; then
            local pid; pid=$(cat "$f")
            echo "== $h holder $pid"
            nsenter -t "$pid" -m -n -- sh -c 'ip -br addr; findmnt -n -o TARGET,FSTYPE /dev/shm; findmnt -n -o TARGET,FSTYPE /tmp'
        fi
    done
    echo "== root namespace /dev/shm mounts"; findmnt -n -o TARGET,SOURCE,FSTYPE /dev/shm || true
}

down() {
    for h in $HOSTS; do
        if ip netns list | grep -qw "$h"; then
            # every process in the host's network namespace is one this script (or its user) started
            for p in $(ip netns pids "$h" 2>/dev/null); do kill -TERM "$p" 2>/dev/null || true; done
        fi
    done
    sleep 1
    for h in $HOSTS; do
        if ip netns list | grep -qw "$h"; then
            for p in $(ip netns pids "$h" 2>/dev/null); do kill -KILL "$p" 2>/dev/null || true; done
            ip netns del "$h"
        fi
        rm -f "$STATE/$h.holder.pid"
    done
    echo "== root namespace /dev/shm mounts after down"; findmnt -n -o TARGET,SOURCE,FSTYPE /dev/shm || true
    ip netns list
}

cmd=${1:-}; shift || true
case "$cmd" in
    up) up ;;
    run) run "$@" ;;
    pid) holder_pid "$1" ;;
    status) status ;;
    down) down ;;
    *) sed -n '2,21p' "$0"; exit 2 ;;
esac
