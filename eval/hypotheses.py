"""The hard protocol's statistics (eval/configs/hard.json, `statistics` and `hypotheses`), from a
merged results JSON (closed_loop.py --out): every hypothesis' paired difference, its bootstrap
interval, McNemar's exact test and the verdict, plus the per-delay and per-task descriptions.

    python eval/hypotheses.py eval/results/hard.json [--json]

An episode is a unit (task, seed); every mode runs the same units, so comparisons are paired. A
mode's outcome on a unit is read from its per-task `failed_seeds` over the run's seeds.
"""

import argparse
import json
import math

import numpy as np


def outcomes(mode, tasks, seeds):
    """[task][seed index] -> 1 (success) or 0, for one mode's results."""
    out = np.zeros((len(tasks), len(seeds)), dtype=np.int8)
    for i, t in enumerate(tasks):
        r = mode["tasks"][t]
        if r["episodes"] != len(seeds):
            raise ValueError(f"{t}: {r['episodes']} episodes, the run has {len(seeds)} seeds")
        failed = set(r["failed_seeds"])
        out[i] = [s not in failed for s in seeds]
    return out


def expand(comparison):
    """'a-d{2,4,6} vs b-d{2,4,6}' -> [(a-d2, b-d2), (a-d4, b-d4), (a-d6, b-d6)]; 'a vs b' -> [(a, b)]."""
    left, right = [s.strip() for s in comparison.split(" vs ")]

    def names(s):
        if "{" not in s:
            return [s]
        stem, rest = s.split("{")
        return [stem + x for x in rest.rstrip("}").split(",")]

    a, b = names(left), names(right)
    if len(a) != len(b):
        raise ValueError(f"unpaired comparison: {comparison}")
    return list(zip(a, b))


def pooled_difference(a, b):
    """Mean over tasks of (success A - success B), averaged over the pairs (delays) with equal
    weight. `a`, `b`: [pairs, tasks, seeds] outcomes."""
    return float((a.mean(axis=2) - b.mean(axis=2)).mean())


def bootstrap(a, b, resamples=10_000, seed=0):
    """95% percentile interval of `pooled_difference` over resamples of the seeds with replacement
    within each task; a resampled seed carries its outcomes at every pair (delay) of both modes."""
    rng = np.random.default_rng(seed)
    _, n_tasks, n_seeds = a.shape
    diffs = np.empty(resamples)
    per_unit = a.astype(np.float64) - b  # [pairs, tasks, seeds]
    for r in range(resamples):
        idx = rng.integers(0, n_seeds, size=(n_tasks, n_seeds))
        picked = np.take_along_axis(per_unit, idx[None], axis=2)
        diffs[r] = picked.mean(axis=2).mean()
    lo, hi = np.percentile(diffs, [2.5, 97.5])
    return float(lo), float(hi)


def mcnemar(a, b):
    """McNemar's exact test on the discordant pairs pooled over pairs and tasks: (A only, B only,
    two-sided p = min(1, 2·P[X ≤ min]) with X ~ Binomial(A only + B only, 1/2))."""
    only_a = int(((a == 1) & (b == 0)).sum())
    only_b = int(((a == 0) & (b == 1)).sum())
    n, k = only_a + only_b, min(only_a, only_b)
    if n == 0:
        return only_a, only_b, 1.0
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2 ** n
    return only_a, only_b, min(1.0, 2 * tail)


def analyse(results, resamples=10_000):
    """Every hypothesis of the results' config: difference, interval, McNemar, verdict, and the
    per-delay and per-task descriptions. A hypothesis whose modes are missing is `incomplete`."""
    cfg = results["config"]
    tasks = cfg["tasks"]
    first, last = results["seeds"]
    seeds = list(range(first, last + 1))
    margin = {"H1": 0.0, "H2": 0.0, "H3": -0.05, "H4": -0.05}
    out = {}
    for name, h in cfg["hypotheses"].items():
        pairs = expand(h["comparison"])
        missing = [m for p in pairs for m in p if m not in results["modes"]]
        if missing:
            out[name] = {"statement": h["statement"], "incomplete": missing}
            continue
        a = np.stack([outcomes(results["modes"][x], tasks, seeds) for x, _ in pairs])
        b = np.stack([outcomes(results["modes"][y], tasks, seeds) for _, y in pairs])
        diff = pooled_difference(a, b)
        lo, hi = bootstrap(a, b, resamples)
        only_a, only_b, p = mcnemar(a, b)
        entry = {"statement": h["statement"], "comparison": h["comparison"], "difference": diff,
                 "ci95": [lo, hi], "mcnemar": {"a_only": only_a, "b_only": only_b, "p": p},
                 "threshold": margin[name], "supported": lo > margin[name]}
        if name == "H4":
            entry["point_within_5_points"] = abs(diff) <= 0.05
        if len(pairs) > 1:
            entry["per_delay"] = {}
            for i, (x, y) in enumerate(pairs):
                plo, phi = bootstrap(a[i:i + 1], b[i:i + 1], resamples)
                entry["per_delay"][f"{x} vs {y}"] = {
                    "difference": pooled_difference(a[i:i + 1], b[i:i + 1]), "ci95": [plo, phi],
                    "mcnemar_p": mcnemar(a[i:i + 1], b[i:i + 1])[2]}
        entry["per_task"] = {}
        for j, t in enumerate(tasks):
            tlo, thi = bootstrap(a[:, j:j + 1], b[:, j:j + 1], resamples)
            entry["per_task"][t] = {"difference": pooled_difference(a[:, j:j + 1], b[:, j:j + 1]),
                                    "ci95": [tlo, thi], "mcnemar_p": mcnemar(a[:, j:j + 1], b[:, j:j + 1])[2]}
        out[name] = entry
    return out


def markdown(analysis):
    """The README's hypotheses table."""
    rows = ["| hypothesis | difference (points) | 95% CI | McNemar p (A only / B only) | verdict |",
            "|---|--:|--:|--:|---|"]
    for name, e in analysis.items():
        if "incomplete" in e:
            rows.append(f"| **{name}** {e['statement']} | – | – | – | not yet measured |")
            continue
        lo, hi = e["ci95"]
        m = e["mcnemar"]
        bar = "0" if e["threshold"] == 0 else "−5 points"
        verdict = f"supported (CI above {bar})" if e["supported"] else f"not supported (CI not above {bar})"
        if "point_within_5_points" in e:
            verdict += "; point estimate within 5 points" if e["point_within_5_points"] else \
                "; point estimate not within 5 points"
        rows.append(f"| **{name}** {e['statement']} | {100 * e['difference']:+.1f} | "
                    f"[{100 * lo:+.1f}, {100 * hi:+.1f}] | {m['p']:.3g} ({m['a_only']} / {m['b_only']}) | "
                    f"{verdict} |")
    return "\n".join(rows)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("results")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    with open(args.results) as f:
        results = json.load(f)
    a = analyse(results)
    print(json.dumps(a, indent=1) if args.json else markdown(a))


if __name__ == "__main__":
    main()
