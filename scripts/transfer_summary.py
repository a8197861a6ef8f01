#!/usr/bin/env python3
"""The transfer table from `scripts/transfer-table`'s JSON files: per held-out row, the mean
wait until pick-up (min) and empty km of every rebalancer, RL against the best of RR, +1,
t-SAR and MCF (those that ran), and against NR; `auto` (the policy or the baseline that served
the history best) against the same best, where it ran (rows with history), and `auto-today`
(the same choice on the day's requests so far) on rows without history. Beside RL against the
best baseline, the same paired over the days (seeds) both ran: the mean of the per-day
differences in minutes with its standard error, and on how many days RL waited less, so a
row's verdict carries its noise.

    scripts/transfer_summary.py models/eval/transfer/*.json
    scripts/transfer_summary.py --per-seed models/eval/transfer/*.json > per-seed.csv

`--per-seed` writes every day instead, one line per row, rebalancer and seed (wait until
pick-up in min, empty km, and what `auto` ran): the table's data in a fraction of the JSONs'
size.
"""

import json
import math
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


def paired(a: dict, b: dict) -> str:
    """``a`` against ``b`` (two rebalancers' results) over the seeds both ran: the mean of the
    per-seed differences in wait until pick-up (min) ± its standard error, and the days ``a``
    waited less, e.g. ``-0.141 ± 0.058 (lower on 6 of 20)``."""
    wb = {s["seed"]: s["pickup_wait_min"]["mean"] for s in b["per_seed"]}
    d = [
        s["pickup_wait_min"]["mean"] - wb[s["seed"]]
        for s in a["per_seed"]
        if s["seed"] in wb
    ]
    n = len(d)
    if n == 0:
        return "-"
    mean = sum(d) / n
    se = math.sqrt(sum((x - mean) ** 2 for x in d) / (n - 1) / n) if n > 1 else math.nan
    lower = sum(x < 0 for x in d)
    return f"{mean:+.3f} ± {se:.3f} (lower on {lower} of {n})"


def row(name: str, d: dict) -> str:
    """One row of the table for one row's JSON (``fleetrl eval --json``)."""
    by = {r["name"]: r for r in d["rebalancers"]}
    rl = by.get("rl") or by.get("rl-no-forecast") or by.get("rl-prior")
    base = [(by[b]["pickup_wait_min"]["mean"], b) for b in BASELINES if b in by]
    best, best_key = min(base)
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
    return (
        f"| {name} | {d['trips']:,} / {d['vehicles']:,} | {w:.3f} | "
        f"{best:.3f} ({LABEL[best_key]}) | {100 * (w / best - 1):+.1f}% | "
        f"{paired(rl, by[best_key])} | "
        f"{100 * (w / nr - 1):+.0f}% | {auto} | {'; '.join(cells)} |"
    )


HEADER = (
    "| held-out row | trips / vehicles | RL | best of RR, +1, t-SAR, MCF | RL against it "
    "| RL against it, paired (min) | RL against NR | auto against it (what it ran, days) "
    "| every rebalancer: wait (min) / empty km |\n"
    "|---|---|---|---|---|---|---|---|---|"
)


def per_seed(name: str, d: dict) -> list[str]:
    """Every day of one row's JSON as CSV lines: row, rebalancer, seed, wait, empty km, picked."""
    lines = []
    for r in d["rebalancers"]:
        for s in r["per_seed"]:
            km = s["km_to_pickup"] + s["km_rebalancing"]
            picked = s.get("auto", {}).get("picked", "")
            lines.append(
                f"{name},{r['name']},{s['seed']},{s['pickup_wait_min']['mean']:.6f},{km:.3f},{picked}"
            )
    return lines


def main() -> None:
    args = sys.argv[1:]
    csv = args[:1] == ["--per-seed"]
    paths = args[1:] if csv else args
    if not paths:
        raise SystemExit(__doc__)
    if csv:
        print("row,rebalancer,seed,pickup_wait_min,empty_km,auto_picked")
        for path in paths:
            print(
                "\n".join(per_seed(Path(path).stem, json.loads(Path(path).read_text())))
            )
        return
    print(HEADER)
    for path in paths:
        print(row(Path(path).stem, json.loads(Path(path).read_text())))


if __name__ == "__main__":
    main()
