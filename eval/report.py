#!/usr/bin/env python3
"""Turns a closed-loop results JSON (`closed_loop.py --out`) into the README's Markdown table,
and, for a config with hypotheses (the hard protocol), their table (eval/hypotheses.py).

    python eval/report.py eval/results/benchmark.json > /tmp/table.md
    python eval/report.py eval/results/hard.json
"""

import json
import sys


def pct(x):
    return f"{100 * x:.0f}"


def main():
    with open(sys.argv[1]) as f:
        r = json.load(f)
    cfg = r["config"]
    tasks = cfg["tasks"]
    short = {t: t.removesuffix("-v3").replace("button-press-topdown", "button").replace("drawer-open", "drawer")
             for t in tasks}
    head = ["mode", "d"] + [short[t] for t in tasks] + ["mean [95% CI]", "length", "actions/inference",
                                                       "chunk ms (p50)", "s/episode", "ms/step"]
    print("| " + " | ".join(head) + " |")
    print("|" + "|".join(["---"] + ["--:"] * (len(head) - 1)) + "|")
    for name, m in r["modes"].items():
        per = m["tasks"]
        n = sum(v["episodes"] for v in per.values())
        length = sum(v["mean_length"] * v["episodes"] for v in per.values()) / n
        api = sum(v["actions_per_inference"] for v in per.values()) / len(per)
        lat = [v["latency_ms"]["p50"] for v in per.values() if v["latency_ms"]]
        wall = sum(v["wall_s_per_episode"] for v in per.values()) / len(per)
        # Wall time per simulated step over all episodes: policy, simulator and rendering.
        step_ms = 1e3 * sum(v["wall_s_per_episode"] * v["episodes"] for v in per.values()) / (length * n)
        lo, hi = m["ci95"]
        row = [name, str(m.get("delay", 0))] + [pct(per[t]["success_rate"]) for t in tasks] + [
            f"**{pct(m['mean_success'])}** [{pct(lo)}, {pct(hi)}]", f"{length:.0f}", f"{api:.1f}",
            f"{sum(lat) / len(lat):.1f}" if lat else "–", f"{wall:.2f}", f"{step_ms:.1f}"]
        print("| " + " | ".join(row) + " |")
    a, b = r["modes"].get("lerobot-isolated-sync"), r["modes"].get("flashvla-isolated-sync")
    if a and b:
        same = sum(set(a["tasks"][t]["failed_seeds"]) == set(b["tasks"][t]["failed_seeds"]) for t in tasks)
        diff = sum(len(set(a["tasks"][t]["failed_seeds"]) ^ set(b["tasks"][t]["failed_seeds"])) for t in tasks)
        n = sum(a["tasks"][t]["episodes"] for t in tasks)
        print()
        print(f"LeRobot and flashvla, stock isolated synchronous with the same noise: {n - diff} of {n} episodes "
              f"end the same way (tasks with identical failed seeds: {same} of {len(tasks)}).")
    if "lerobot_check" in r:
        lc = r["lerobot_check"]
        cl = lc["closed_loop"]
        print(f"Step-by-step check ({lc['task']}, seed {lc['seed']}): on LeRobot's own observations all "
              f"{lc['inferences']} inferences' executed actions agree to {lc['teacher_forced_max_abs_diff']:.1e}; "
              f"in closed loop {cl['steps_flashvla']} vs {cl['steps_lerobot']} steps, first action apart by more "
              f"than {lc['tolerance']:.0e} at step {cl['first_step_apart']}.")
    if "hypotheses" in cfg:
        import hypotheses

        print()
        print(hypotheses.markdown(hypotheses.analyse(r)))
    if r.get("controls"):
        c = r["controls"]
        print()
        print("Controls on the same seeds: scripted expert "
              + ", ".join(f"{short[t]} {pct(c[t]['expert'])}%" for t in tasks)
              + "; zero actions " + ", ".join(f"{short[t]} {pct(c[t]['zero_action'])}%" for t in tasks) + ".")


if __name__ == "__main__":
    main()
