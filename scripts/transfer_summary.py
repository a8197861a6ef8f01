#!/usr/bin/env python3
"""The transfer table from `scripts/transfer-table`'s JSON files: per held-out row, the mean
wait until pick-up (min) and empty km of every rebalancer, RL against the best of RR, +1,
t-SAR and MCF (those that ran), and against NR; `auto` (the policy or the baseline that served
the history best) against the same best, where it ran (rows with history), and `auto-today`
(the same choice on the day's requests so far) on rows without history.

    scripts/transfer_summary.py models/eval/transfer/*.json
"""

import json
import sys
from pathlib import Path

ORDER = [
    "nr",
    "rl",
    "auto",
    "auto-today",
    "rl-no-forecast",
    "rl-prior",
    "rl-prior-no-forecast",
    "sar-star",
    "t-sar",
    "plus-one",
    "mcf",
    "rr",
]
LABEL = {
    "nr": "NR",
    "rl": "RL",
    "auto": "auto",
    "auto-today": "auto-today",
    "rl-no-forecast": "RL no F",
    "rl-prior": "RL a=0",
    "rl-prior-no-forecast": "RL a=0 no F",
    "sar-star": "SAR*",
    "t-sar": "t-SAR",
    "plus-one": "+1",
    "mcf": "MCF",
    "rr": "RR",
}
BASELINES = ["rr", "plus-one", "t-sar", "mcf"]


def main() -> None:
    rows = []
    for path in sys.argv[1:]:
        d = json.loads(Path(path).read_text())
        by = {r["name"]: r for r in d["rebalancers"]}
        rl = by.get("rl") or by.get("rl-no-forecast") or by.get("rl-prior")
        base = [
            (by[b]["pickup_wait_min"]["mean"], LABEL[b]) for b in BASELINES if b in by
        ]
        best, best_name = min(base)
        nr = by["nr"]["pickup_wait_min"]["mean"]
        w = rl["pickup_wait_min"]["mean"]
        cells = []
        for k in ORDER:
            if k in by:
                r = by[k]
                cells.append(
                    f"{LABEL[k]} {r['pickup_wait_min']['mean']:.2f} / {r['empty_km']['mean']:,.0f}"
                )
        if "auto" in by:
            a = by["auto"]["pickup_wait_min"]["mean"]
            picks = {}
            for s in by["auto"]["per_seed"]:
                picks[s["auto"]["picked"]] = picks.get(s["auto"]["picked"], 0) + 1
            ran = ", ".join(f"{LABEL[k]} {n}" for k, n in sorted(picks.items()))
            auto = f"{a:.3f} ({100 * (a / best - 1):+.1f}%; ran {ran})"
        elif "auto-today" in by:
            today = by["auto-today"]
            a = today["pickup_wait_min"]["mean"]
            days = today["per_seed"]
            changed = sum(
                any(c["picked"] != "rl-no-forecast" for c in s.get("auto_today", []))
                for s in days
            )
            auto = (
                f"{a:.3f} ({100 * (a / best - 1):+.1f}%; on the day so far:"
                f" kept RL no F {len(days) - changed}, changed {changed})"
            )
        else:
            auto = "- (no history)"
        rows.append(
            f"| {Path(path).stem} | {d['trips']:,} / {d['vehicles']:,} | {w:.3f} | "
            f"{best:.3f} ({best_name}) | {100 * (w / best - 1):+.1f}% | "
            f"{100 * (w / nr - 1):+.0f}% | {auto} | {'; '.join(cells)} |"
        )
    print(
        "| held-out row | trips / vehicles | RL | best of RR, +1, t-SAR, MCF | RL against it "
        "| RL against NR | auto against it (what it ran, days) "
        "| every rebalancer: wait (min) / empty km |"
    )
    print("|---|---|---|---|---|---|---|---|")
    print("\n".join(rows))


if __name__ == "__main__":
    main()
