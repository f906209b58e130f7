#!/usr/bin/env python3
"""Compares two reasoning variants of an adawam-eval run on one split.

    python3 scripts/compare-variants.py EPISODES_JSON SPLIT VARIANT_A VARIANT_B

Reads the per-episode records adawam-eval wrote (episodes.json), keeps the
episodes of SPLIT, and prints for each variant its success count and Wilson
95% interval, then the difference in success rate (A - B) with its Newcombe
95% interval, the two-sided Fisher exact test of the two proportions, and,
over the world seeds both variants ran (the evaluation gives every variant
the same seeds), the exact two-sided McNemar test of the paired outcomes.
Standard library only.
"""

import json
import math
import sys

Z = 1.959963984540054


def wilson(k, n):
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    d = 1 + Z * Z / n
    c = (p + Z * Z / (2 * n)) / d
    h = Z * math.sqrt(p * (1 - p) / n + Z * Z / (4 * n * n)) / d
    return (max(0.0, c - h), min(1.0, c + h))


def newcombe(k1, n1, k2, n2):
    """Newcombe's hybrid score interval for p1 - p2 (method 10)."""
    p1, p2 = k1 / n1, k2 / n2
    l1, u1 = wilson(k1, n1)
    l2, u2 = wilson(k2, n2)
    d = p1 - p2
    lo = d - math.sqrt((p1 - l1) ** 2 + (u2 - p2) ** 2)
    hi = d + math.sqrt((u1 - p1) ** 2 + (p2 - l2) ** 2)
    return (lo, hi)


def fisher_two_sided(k1, n1, k2, n2):
    """Two-sided Fisher exact p: the probability, under the hypergeometric
    law with the margins fixed, of tables no more likely than the observed."""
    total, successes = n1 + n2, k1 + k2

    def prob(a):
        return (
            math.comb(successes, a)
            * math.comb(total - successes, n1 - a)
            / math.comb(total, n1)
        )

    observed = prob(k1)
    lo, hi = max(0, successes - n2), min(successes, n1)
    return min(
        1.0,
        sum(prob(a) for a in range(lo, hi + 1) if prob(a) <= observed * (1 + 1e-9)),
    )


def mcnemar_exact(b, c):
    """Exact two-sided McNemar p from the discordant pairs b and c."""
    n = b + c
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(0, min(b, c) + 1)) / 2**n
    return min(1.0, 2 * tail)


def main():
    if len(sys.argv) != 5:
        sys.exit(__doc__)
    path, split, a, b = sys.argv[1:]
    episodes = json.load(open(path))
    by = {}
    for e in episodes:
        if e["split"] == split and e["variant"] in (a, b):
            by.setdefault(e["variant"], {})[e["seed"]] = bool(e["success"])
    for v in (a, b):
        if v not in by:
            sys.exit(f"no {split} episodes of variant {v!r} in {path}")
    (ka, na), (kb, nb) = (
        (sum(by[v].values()), len(by[v])) for v in (a, b)
    )
    for v, k, n in ((a, ka, na), (b, kb, nb)):
        lo, hi = wilson(k, n)
        print(f"{v} ({split}): {k}/{n} = {100 * k / n:.1f}% (95% CI {100 * lo:.1f}-{100 * hi:.1f}%)")
    lo, hi = newcombe(ka, na, kb, nb)
    print(
        f"difference {a} - {b}: {100 * (ka / na - kb / nb):+.1f} points "
        f"(95% CI {100 * lo:+.1f} to {100 * hi:+.1f})"
    )
    print(f"Fisher exact (two-sided): p = {fisher_two_sided(ka, na, kb, nb):.4g}")
    seeds = sorted(set(by[a]) & set(by[b]))
    only_a = sum(1 for s in seeds if by[a][s] and not by[b][s])
    only_b = sum(1 for s in seeds if by[b][s] and not by[a][s])
    print(
        f"paired over {len(seeds)} shared seeds: {only_a} solved only by {a}, "
        f"{only_b} only by {b}; McNemar exact (two-sided): p = {mcnemar_exact(only_a, only_b):.4g}"
    )


if __name__ == "__main__":
    main()
