"""integrations/summarize.py: the table's means and the policy's paired differences."""

import json
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parent.parent / "summarize.py"


def kpi(rebalancer: str, seed: int | None, wait: float) -> dict:
    r = {
        "rebalancer": rebalancer,
        "mean_pickup_wait_min": wait,
        "mean_rider_wait_min": wait + 1.0,
        "share_served": 0.9,
        "cancelled": 10,
        "empty_km": 100.0,
        "advice": {"vehicles_sent": 4, "arrived": 2, "sent_then_dispatched": 1},
    }
    if seed is not None:
        r["seed"] = seed
    return r


def summarize(tmp_path: Path, runs: list[dict]) -> str:
    paths = []
    for i, r in enumerate(runs):
        p = tmp_path / f"{i}.json"
        p.write_text(json.dumps(r))
        paths.append(str(p))
    out = subprocess.run(
        [sys.executable, str(SCRIPT), *paths],
        capture_output=True,
        text=True,
        check=True,
    )
    return out.stdout


def test_pairs_the_policy_with_each_rebalancer_on_the_seeds_both_ran(tmp_path):
    out = summarize(
        tmp_path,
        [
            kpi("none", 0, 12.0),
            kpi("rl", 0, 10.0),
            kpi("rl", 1, 11.0),
            kpi("rl", 2, 9.0),
            kpi("plus-one", 0, 10.5),
            kpi("plus-one", 1, 10.5),
            # A file without a seed (an older run) counts in the table, not in the pairs.
            kpi("plus-one", None, 30.0),
            # Seed 2 of another simulator: not a pair of rl's seed 2.
            {**kpi("plus-one", 2, 1.0), "simulator": "hive"},
            # Not a KPI file (fleetrl eval's JSON beside them): left out, said on stderr.
            {"scenario": "requests", "rebalancers": []},
        ],
    )
    lines = out.splitlines()
    rl = next(line for line in lines if line.startswith("| `rl`"))
    assert "| 3 | 10.000 | -16.7 % |" in rl
    plus = next(line for line in lines if line.startswith("| `plus-one`"))
    assert "| 4 | 13.000 |" in plus
    # Seeds 0 and 1: differences -0.5 and +0.5.
    assert "`rl` - `plus-one`, paired on seeds 0, 1: +0.000 ± 0.500 min" in out
    assert "`rl` at or below on 1 of 2" in out
    # none shares one seed with rl: too few to pair.
    assert "`rl` - `none`" not in out
