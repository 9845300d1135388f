#!/usr/bin/env python3
"""Plots what `launch export` wrote: the figure of docs/export.md.

No trace viewer could be run offline here (Perfetto's UI is a web page; Chromium's
chrome://tracing does not load headless), so this draws, with matplotlib, (top) the
`/truth` channel of the MCAP over the trace's window: loop latency, wake lateness and the
missed ticks, read with the official MCAP reader; (bottom) the trace's spans of the few
ticks around the window's first miss, one row per track, as a timeline viewer shows them.

    python tools/plot_export.py RUN/record.mcap RUN/trace.json OUT.png

Needs `mcap`, `zstandard`, `lz4` and `matplotlib` (not part of the test venv).
"""

import json
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from mcap.reader import make_reader  # noqa: E402

ROWS = [
    (1, 1, ("tick",), "plant: tick"),
    (1, 1, ("publish measurement", "await command", "integrate"), "plant: stages"),
    (1, 1, ("command back",), "plant: command back"),
    (1, 2, ("wake lateness",), "plant: wake lateness"),
    (2, 1, ("observe", "observer compute"), "observer"),
    (3, 1, ("control", "controller compute"), "controller"),
]
COLOURS = {
    "tick": "#c8c8e8", "publish measurement": "#6fa8dc", "await command": "#f6b26b",
    "integrate": "#93c47d", "command back": "#e06666", "wake lateness": "#b4a7d6",
    "observe": "#76a5af", "observer compute": "#45818e", "control": "#ffd966",
    "controller compute": "#bf9000",
}


def truth_series(path, t_from, t_to):
    t, lat, late, miss = [], [], [], []
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(topics=["/truth"]):
            m = json.loads(message.data)
            s = m["sample_time_s"]
            if not t_from <= s < t_to:
                continue
            t.append(s)
            lat.append(m.get("loop_latency_us"))
            late.append(m["wake_lateness_us"])
            if m["deadline_miss"] or m["tick_kind"] == "Skipped":
                miss.append(s)
    return t, lat, late, miss


def main():
    mcap_path, trace_path, out = sys.argv[1:4]
    with open(trace_path) as f:
        trace = json.load(f)
    events = trace["traceEvents"]
    misses = [e for e in events if e["ph"] == "i" and e["name"] in ("deadline miss", "skipped tick")]
    ticks = [e for e in events if e["ph"] == "X" and e["name"] == "tick"]
    first = min(misses, key=lambda e: e["ts"]) if misses else ticks[len(ticks) // 2]
    k0 = first["args"]["tick"]
    wanted = set(range(k0 - 3, k0 + 4))
    tick_ts = {e["args"]["tick"]: e["ts"] for e in ticks}
    t_first = min(tick_ts[k] for k in wanted if k in tick_ts)
    # The window of run time, from the ticks the trace holds (h = 100 us).
    h = 1e-4
    k_min, k_max = min(tick_ts), max(tick_ts)
    t, lat, late, miss = truth_series(mcap_path, k_min * h, (k_max + 1) * h)

    fig, (a, b) = plt.subplots(2, 1, figsize=(12, 7.5), gridspec_kw={"height_ratios": [1, 1.2]})
    a.plot(t, [v if v is not None else float("nan") for v in lat], lw=0.6, label="loop latency (/truth.loop_latency_us)")
    a.plot(t, late, lw=0.6, label="wake lateness (/truth.wake_lateness_us)")
    for s in miss:
        a.axvline(s, color="red", lw=0.4, alpha=0.4)
    a.set_yscale("log")
    a.set_xlabel("run time t_k [s]")
    a.set_ylabel("us")
    a.set_title(f"MCAP /truth over the trace's window: {len(miss)} missed or skipped ticks (red)")
    a.legend(loc="upper right", fontsize=8)

    for row, (pid, tid, names, label) in enumerate(ROWS):
        for e in events:
            if e["ph"] != "X" or e["pid"] != pid or e["tid"] != tid or e["name"] not in names:
                continue
            if e["args"].get("tick") not in wanted:
                continue
            x = (e["ts"] - t_first) / 1e3
            b.broken_barh([(x, max(e["dur"] / 1e3, 0.0005))], (row - 0.4, 0.8),
                          color=COLOURS[e["name"]], edgecolor="black", linewidth=0.2)
    for e in misses:
        if e["args"]["tick"] in wanted:
            b.plot((e["ts"] - t_first) / 1e3, 0, marker="v", color="red", markersize=9)
    b.set_yticks(range(len(ROWS)), [r[3] for r in ROWS])
    b.invert_yaxis()
    b.set_xlabel(f"ms from tick {k0 - 3} (trace.json, us from the run's t0)")
    b.set_title(f"trace.json: ticks {k0 - 3}..{k0 + 3} around the window's first miss (red: its instant)")
    handles = [plt.Rectangle((0, 0), 1, 1, color=c) for c in COLOURS.values()]
    b.legend(handles, COLOURS.keys(), fontsize=7, ncol=5, loc="lower right")
    fig.tight_layout()
    fig.savefig(out, dpi=90)


if __name__ == "__main__":
    main()
