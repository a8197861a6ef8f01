"""scripts/transfer_summary.py: the transfer table's row, its paired difference included."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "scripts"))

from transfer_summary import paired, per_seed, row  # noqa: E402


def result(name, waits, km=100.0):
    """One rebalancer's entry in `fleetrl eval --json`, its days' waits at seeds 0, 1, ..."""
    days = [
        {
            "seed": s,
            "pickup_wait_min": {"mean": w},
            "km_to_pickup": km / 4,
            "km_rebalancing": 3 * km / 4,
        }
        for s, w in enumerate(waits)
    ]
    return {
        "name": name,
        "pickup_wait_min": {"mean": sum(waits) / len(waits)},
        "empty_km": {"mean": km},
        "per_seed": days,
    }


def test_paired_is_the_mean_of_the_per_day_differences_with_its_standard_error():
    a = result("rl", [1.0, 2.0, 3.0, 4.0])
    b = result("mcf", [1.5, 2.0, 2.5, 5.0])
    # Differences -0.5, 0, 0.5, -1: mean -0.25, sample sd 0.6455, standard error 0.3227.
    assert paired(a, b) == "-0.250 ± 0.323 (lower on 2 of 4)"


def test_paired_pairs_by_seed_not_by_position():
    a = result("rl", [1.0, 2.0, 3.0])
    b = result("mcf", [9.0, 2.5, 3.5])
    b["per_seed"] = b["per_seed"][1:]  # seeds 1 and 2 only
    assert paired(a, b) == "-0.500 ± 0.000 (lower on 2 of 2)"


def test_a_row_compares_rl_with_the_best_baseline_by_mean():
    day = {
        "trips": 354,
        "vehicles": 8,
        "rebalancers": [
            result("nr", [8.0, 8.2]),
            result("rl", [7.4, 7.6]),
            result("plus-one", [7.9, 7.8]),
            result("mcf", [7.3, 7.5]),
        ],
    }
    line = row("chicago-north-8", day)
    cols = [c.strip() for c in line.strip("|").split("|")]
    assert cols[0] == "chicago-north-8"
    assert cols[1] == "354 / 8"
    assert cols[3] == "7.400 (MCF)"
    assert cols[4] == "+1.4%"
    assert cols[5] == "+0.100 ± 0.000 (lower on 0 of 2)"
    assert cols[7] == "- (no history)"


def test_a_row_without_a_baseline_is_an_error():
    day = {"trips": 1, "vehicles": 1, "rebalancers": [result("nr", [1.0]), result("rl", [1.0])]}
    with pytest.raises(ValueError):
        row("empty", day)


def test_per_seed_writes_every_day_with_its_empty_km_and_what_auto_ran():
    auto = result("auto", [2.0, 3.0], km=40.0)
    auto["per_seed"][0]["auto"] = {"picked": "mcf"}
    auto["per_seed"][1]["auto"] = {"picked": "rl"}
    day = {"trips": 10, "vehicles": 2, "rebalancers": [result("nr", [1.5, 2.5]), auto]}
    assert per_seed("north", day) == [
        "north,nr,0,1.500000,100.000,",
        "north,nr,1,2.500000,100.000,",
        "north,auto,0,2.000000,40.000,mcf",
        "north,auto,1,3.000000,40.000,rl",
    ]
