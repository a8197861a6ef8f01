"""The HIVE bridge end to end, as scripts/cosim runs it: real NREL HIVE (Denver, the first two
simulated hours), the real `fleetrl serve` binary, the bridge's webhook as the dispatcher."""

import json
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[3]


def cosim(tmp_path: Path, rebalancer: str) -> dict:
    out = tmp_path / f"{rebalancer}.json"
    run_dir = tmp_path / rebalancer
    done = subprocess.run(
        [
            str(REPO / "scripts" / "cosim"),
            "hive",
            "--scenario",
            "denver_downtown",
            "--hours",
            "2",
            "--rebalancer",
            rebalancer,
            "--json",
            str(out),
            "--run-dir",
            str(run_dir),
        ],
        check=False,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-4000:]
    assert "hive denver_downtown" in done.stderr  # progress lines
    return json.loads(out.read_text())


def audit(result: dict) -> list[dict]:
    text = (Path(result["run_dir"]) / "audit.jsonl").read_text()
    return [json.loads(line) for line in text.splitlines() if line]


def test_the_policys_advice_reaches_hive_and_hives_dispatcher_still_serves(tmp_path):
    r = cosim(tmp_path, "rl")
    assert (r["simulator"], r["version"], r["scenario"], r["rebalancer"]) == (
        "hive",
        "1.3.1",
        "denver_downtown",
        "rl",
    )
    assert r["seed"] == 0  # the default, recorded with the KPIs
    # Snapshots reach the service: one a simulated minute.
    assert r["service"]["snapshots_accepted"] == 120
    # The advice arrives at the bridge's webhook, every interval (30 min, and the first).
    a = r["advice"]
    assert a["issued"] == r["service"]["advice_issued"] == 4
    assert a["delivered"] == a["issued"] == r["service"]["advice_delivered"]
    assert a["rebalancing_requests"] > 0
    # Vehicles are sent, reach the advice's cells, and HIVE's own dispatcher serves them after.
    assert 0 < a["vehicles_sent"] <= a["rebalancing_requests"]
    assert a["arrived"] > 0
    assert a["sent_then_dispatched"] > 0
    # HIVE's own records.
    assert r["requests"] > 100 and 0 < r["picked_up"] <= r["requests"]
    assert 0 < r["mean_pickup_wait_min"] < 10
    assert r["empty_km"] > 0 and r["total_km"] > r["empty_km"]
    events = audit(r)
    issued = [e for e in events if e["event"] == "issued"]
    assert len(issued) == 4 and all(e["rebalancer"] == "rl" for e in issued)
    assert sum(e["event"] == "delivered" for e in events) == 4


def test_without_rebalancing_nothing_is_sent_and_hive_serves_alone(tmp_path):
    r = cosim(tmp_path, "none")
    a = r["advice"]
    assert a["issued"] == a["delivered"] == 4
    assert a["rebalancing_requests"] == a["vehicles_sent"] == 0
    assert r["picked_up"] > 100


def test_rl_lookahead_checks_hives_fleet_where_each_busy_vehicle_frees_up(tmp_path):
    r = cosim(tmp_path, "rl-lookahead")
    a = r["advice"]
    assert a["issued"] == a["delivered"] == 4
    outcomes = r["service"]["lookahead"]
    # Every interval's decision has its outcome, and every busy vehicle of HIVE's snapshots
    # says where it becomes free: none goes unchecked for want of it, and no check fails.
    assert sum(outcomes.values()) == 4, outcomes
    assert outcomes["no_free_at"] == outcomes["failed"] == outcomes["no_history"] == 0
    assert outcomes["no_network"] == 0
    issued = [e for e in audit(r) if e["event"] == "issued"]
    assert all(e["rebalancer"] == "rl-lookahead" for e in issued)
    # A held decision goes out empty.
    assert sum(e["requests"] == 0 for e in issued) >= outcomes["held"]
