#!/usr/bin/env python3
"""Prints the adaptive-step benchmark as a Markdown table, from criterion's
estimates in target/criterion/adaptive_step/ (run the bench first):

    cargo bench -p adawam-models --bench adaptive_step -- --noplot
    python3 scripts/bench-table.py

Per-case median time per step, chunks per second, and two ratios measured
in the same run: throughput at B over throughput at B = 1 (batching gain),
and time per step over the always-visual time at the same B.
"""
import json
import pathlib
import sys

root = pathlib.Path(__file__).resolve().parent.parent / "target" / "criterion" / "adaptive_step"
cases = ["action_only", "adaptive_vr25", "always_visual"]
batches = [1, 4, 16, 32]


def median_ms(case, b):
    p = root / case / str(b) / "new" / "estimates.json"
    if not p.exists():
        sys.exit(f"missing {p}: run the bench first")
    return json.loads(p.read_text())["median"]["point_estimate"] / 1e6


t = {(c, b): median_ms(c, b) for c in cases for b in batches}
print("| case | B | median ms / step | chunks / s | gain vs B=1 | time vs always_visual |")
print("|---|---|---|---|---|---|")
for c in cases:
    for b in batches:
        ms = t[(c, b)]
        thr = b / ms * 1e3
        gain = thr / (1 / t[(c, 1)] * 1e3)
        rel = ms / t[("always_visual", b)]
        print(f"| {c} | {b} | {ms:.1f} | {thr:.0f} | {gain:.2f} | {rel:.2f} |")
