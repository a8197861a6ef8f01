"""One markdown table from `scripts/cosim` KPI files: a row per rebalancer, the mean over its
files (one per seed), in the order of `REBALANCERS`.

    python3 integrations/summarize.py runs/denver-*.json
"""

from __future__ import annotations

import json
import statistics
import sys
from collections import defaultdict
from pathlib import Path

ORDER = ("none", "plus-one", "t-sar", "mcf", "rl")


def main(paths: list[str]) -> int:
    if not paths:
        print(__doc__, file=sys.stderr)
        return 2
    runs = defaultdict(list)
    for p in paths:
        r = json.loads(Path(p).read_text())
        runs[r["rebalancer"]].append(r)
    base = runs.get("none")
    print(
        "| rebalancer | runs | wait until pick-up (min) | vs none | rider's wait (min) | vs none"
        " | served | cancelled | empty km | vehicles sent / arrived / then dispatched |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")

    def mean(rs, key):
        return statistics.mean(r[key] for r in rs)

    for name in sorted(
        runs, key=lambda n: ORDER.index(n) if n in ORDER else len(ORDER)
    ):
        rs = runs[name]
        wait, rider = mean(rs, "mean_pickup_wait_min"), mean(rs, "mean_rider_wait_min")
        vs = ["-", "-"]
        if base and name != "none":
            vs = [
                f"{100 * (wait / mean(base, 'mean_pickup_wait_min') - 1):+.1f} %",
                f"{100 * (rider / mean(base, 'mean_rider_wait_min') - 1):+.1f} %",
            ]
        adv = [
            statistics.mean(r["advice"][k] for r in rs)
            for k in ("vehicles_sent", "arrived")
        ]
        then = statistics.mean(r["advice"]["sent_then_dispatched"] for r in rs)
        print(
            f"| `{name}` | {len(rs)} | {wait:.3f} | {vs[0]} | {rider:.3f} | {vs[1]}"
            f" | {100 * mean(rs, 'share_served'):.1f} % | {mean(rs, 'cancelled'):.0f}"
            f" | {mean(rs, 'empty_km'):.0f} | {adv[0]:.0f} / {adv[1]:.0f} / {then:.0f} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
