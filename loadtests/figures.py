#!/usr/bin/env python3
"""Reads one run of loadtests/figures.sh (a folder of summary.json files) and
prints the figures of docs/performance.md as markdown; also writes it to
<folder>/figures.md.

    python3 loadtests/figures.py target/perf/<time>
"""

import json
import pathlib
import sys


def main():
    d = pathlib.Path(sys.argv[1])

    def run(label):
        return json.loads((d / label / "summary.json").read_text())

    def inproc(name):
        """An in-process reference: the mean of the runs before and after the
        server loads (figures.sh), or the one run when there is no second."""
        runs = [json.loads(p.read_text()) for p in (d / f"{name}.json", d / f"{name}_after.json")
                if p.exists()]
        mean = dict(runs[0])
        for k in ("median_step_ms", "chunks_per_s", "vr_fired"):
            mean[k] = sum(r[k] for r in runs) / len(runs)
        return mean

    sat = {n: run(f"sat_grpc_{n}") for n in (1, 16, 32)}
    ip = {b: inproc(f"inproc_b{b}") for b in (1, 8, 16, 32) if (d / f"inproc_b{b}.json").exists()}
    lines = []
    add = lines.append

    # Saturation: the saturating run (16 or 32 closed-loop robots) that got
    # the most chunks/s, against the in-process step at the batch it formed.
    n_sat = max((16, 32), key=lambda n: sat[n]["throughput"])
    s_sat = sat[n_sat]
    batch = s_sat["server"]["mean_batch"].get("perceive", 0)
    ref = min(ip, key=lambda b: abs(b - batch))
    add("| figure | what it compares | measured | goal |")
    add("|---|---|---|---|")
    add(f"| serving overhead | server chunks/s at saturation ({n_sat} gRPC robots, action-only: "
        f"{s_sat['throughput']:.1f}, mean batch {batch:.1f}) ÷ in-process at B={ref} action-only "
        f"({ip[ref]['chunks_per_s']:.1f}) | **{s_sat['throughput'] / ip[ref]['chunks_per_s']:.2f}** | ≥ 0.95 |")
    paced = inproc("inproc_b1_10hz")
    for api in ("grpc", "http"):
        low = run(f"low_{api}")
        added = low["latency_ms"]["p50"] - paced["median_step_ms"]
        add(f"| added latency ({api}) | p50 of one robot at 10 Hz ({low['latency_ms']['p50']:.2f} ms) − "
            f"in-process B=1 median step at 10 Hz ({paced['median_step_ms']:.2f} ms; back to back "
            f"{ip[1]['median_step_ms']:.2f}); the server's own split: "
            f"queue p50 {low['queue_ms']['p50']:.2f}, other p50 {low['overhead_ms']['p50']:.2f} ms | "
            f"**{added:.2f} ms** | < 1 ms |")
    for n in (16, 32):
        add(f"| batching gain ({n}) | chunks/s with {n} robots ({sat[n]['throughput']:.1f}) ÷ with 1 "
            f"({sat[1]['throughput']:.1f}) | **{sat[n]['throughput'] / sat[1]['throughput']:.2f}** | |")
    vr = {0.0: sat[32], 0.1: run("vr_0.1"), 0.25: run("vr_0.25"), 1.0: run("vr_1.0")}
    ms = {f: 1000.0 / r["throughput"] for f, r in vr.items()}
    ipv = {0.0: ip[32], **{f: inproc(f"inproc_b32_vr{f}") for f in (0.1, 0.25, 1.0)}}
    ipms = {f: 1000.0 / r["chunks_per_s"] for f, r in ipv.items()}

    def ip_at(x):
        """In-process ms per chunk at <VR> fraction x, linear between the
        measured fractions: a closed loop fires fewer <VR> rows than its
        session share (dreaming robots are slower), so the served ratio is
        set beside the in-process one at the fraction that really fired."""
        fs = sorted(ipms)
        for lo, hi in zip(fs, fs[1:]):
            if x <= hi:
                return ipms[lo] + (ipms[hi] - ipms[lo]) * (x - lo) / (hi - lo)
        return ipms[fs[-1]]

    cells = ", ".join(
        f"{f}: {ms[f]:.2f} ms → **{ms[f] / ms[1.0]:.2f}** (fired {vr[f]['visual_fire_rate']:.2f}; "
        f"in-process {ipms[f] / ipms[1.0]:.2f} at {f}, "
        f"{ip_at(vr[f]['visual_fire_rate']) / ipms[1.0]:.2f} at the fired fraction)"
        for f in (0.0, 0.1, 0.25, 1.0))
    add(f"| adaptive saving | wall time per chunk at saturation at each `<VR>` fraction ÷ always-visual | {cells} | |")
    iso_a, iso_m = run("iso_action_only"), run("iso_mixed")
    p99_a = iso_a["latency_ms"]["p99"]
    p99_m = iso_m["latency_by_mode_ms"]["action_only"]["p99"]
    cost = sat[32]["throughput"] / vr[1.0]["throughput"]
    util = lambda r, dreaming: r / sat[32]["throughput"] * ((1 - dreaming) + dreaming * cost)
    add(f"| isolation | action-only p99 under a mixed Poisson load, 25% of sessions dreaming "
        f"({iso_m['offered_rate']}/s, fired {iso_m['visual_fire_rate']:.2f}: {p99_m:.1f} ms) ÷ under an "
        f"action-only load at the same executor utilisation ({iso_a['offered_rate']}/s: {p99_a:.1f} ms); "
        f"utilisation ≈ {util(iso_m['offered_rate'], 0.25):.2f} and {util(iso_a['offered_rate'], 0.0):.2f} "
        f"(a dreaming chunk costs {cost:.2f} action-only ones) | **{p99_m / p99_a:.2f}** | ≤ 1.2 |")
    cells = []
    for label in ("low_grpc", "low_http", f"sat_grpc_{n_sat}"):
        a = (run(label).get("server") or {}).get("added_ms")
        if a:
            cells.append(f"{label}: p50 {a['p50']:.3f} ms, mean {a['mean']:.3f} ms over {a['steps']:.0f} steps")
    if cells:
        add("| time the server adds | `adawam_request_overhead_seconds`: handler in → reply out, less the "
            f"scheduler queue and the model compute (module timings and the staged model's own work around them), from the server's own histogram | {'; '.join(cells)} | p50 ≤ 0.5 ms |")
    mem = json.loads((d / "memory.json").read_text())
    add(f"| memory | RSS per active session (stepped 3x, {mem['active']} of them) · RSS of "
        f"{mem['idle']:,} idle sessions | **{mem['per_active_kib']:.0f} KiB** · "
        f"**{mem['per_idle_kib'] * mem['idle'] / 1024:.1f} MiB** ({mem['per_idle_kib']:.1f} KiB each; "
        f"baseline {mem['baseline_mib']:.0f} MiB) | |")
    add("")
    add("Other runs of the same folder:")
    add("")
    add("| run | chunks/s | p50 ms | p99 ms | errors |")
    add("|---|---|---|---|---|")
    for p in sorted(d.glob("*/summary.json")):
        r = json.loads(p.read_text())
        add(f"| {r['label']} ({r['target']}, {r['pattern']}, {r['sessions']} sessions) | {r['throughput']:.1f} | "
            f"{r['latency_ms']['p50']:.1f} | {r['latency_ms']['p99']:.1f} | {r['errors'] or 0} |")
    text = "\n".join(lines)
    (d / "figures.md").write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
