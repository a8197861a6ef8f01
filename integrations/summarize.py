"""One markdown table from `scripts/cosim` KPI files: a row per rebalancer, the mean over its
files (one per seed), in the order of `ORDER`; then, for `rl` and each rebalancer it shares
two or more seeds with, the paired difference of the wait until pick-up on those seeds (a
seed places the same fleet and history for both, so the pairs differ by the advice alone).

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
        if not isinstance(r, dict) or "rebalancer" not in r or "advice" not in r:
            print(f"{p}: not a scripts/cosim KPI file, left out", file=sys.stderr)
            continue
        runs[r["rebalancer"]].append(r)
    if not runs:
        print("no scripts/cosim KPI file among them", file=sys.stderr)
        return 2
    base = runs.get("none")
    print(
        "| rebalancer | runs | wait until pick-up (min) | vs none | rider's wait (min) | vs none"
        " | served | cancelled | empty km | vehicles sent / arrived / then dispatched |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")

    def mean(rs, key):
        return statistics.mean(r[key] for r in rs)

    for name in ordered(runs):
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
    for line in paired(runs):
        print(line)
    return 0


def ordered(runs: dict) -> list[str]:
    """The rebalancers of `runs` in the order of `ORDER`, any others after them."""
    return sorted(runs, key=lambda n: ORDER.index(n) if n in ORDER else len(ORDER))


def paired(runs: dict, policy: str = "rl") -> list[str]:
    """`policy` against each rebalancer on the seeds both ran (files that name their `seed`):
    the mean difference of the wait until pick-up, its standard error, and on how many of
    those seeds the policy's is at or below the other's."""

    def by_seed(name):
        # A seed is the same run only in the same simulator and scenario.
        out = {}
        for r in runs.get(name, ()):
            if "seed" not in r:
                continue
            key = (r.get("simulator"), r.get("scenario"), r["seed"])
            if key in out:
                print(
                    f"{name}: two files of seed {r['seed']}; the pairs use the last",
                    file=sys.stderr,
                )
            out[key] = r["mean_pickup_wait_min"]
        return out

    mine = by_seed(policy)
    lines = []
    for name in ordered(runs):
        other = by_seed(name)
        seeds = sorted(set(mine) & set(other))
        if name == policy or len(seeds) < 2:
            continue
        d = [mine[s] - other[s] for s in seeds]
        se = statistics.stdev(d) / len(d) ** 0.5
        at_or_below = sum(x <= 0 for x in d)
        lines.append(
            f"\n`{policy}` - `{name}`, paired on seeds {', '.join(str(k[2]) for k in seeds)}:"
            f" {statistics.mean(d):+.3f} ± {se:.3f} min (standard error);"
            f" `{policy}` at or below on {at_or_below} of {len(d)}"
        )
    return lines


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
