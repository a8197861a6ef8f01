"""The SUMO bridge end to end, as scripts/cosim runs it: real SUMO (a 2 x 2 km cut of the
bundled Manhattan network, 20 minutes of its requests and the 30-minute drain, 25 taxis under
SUMO's greedy dispatch), the real `fleetrl serve` binary, the bridge's webhook as the operator's
dispatcher."""

import json
import subprocess
import xml.etree.ElementTree as ET
from pathlib import Path

REPO = Path(__file__).resolve().parents[3]
MIDTOWN = ["40.745", "-73.995", "40.765", "-73.970"]


def cosim(tmp_path: Path, rebalancer: str) -> dict:
    out = tmp_path / f"{rebalancer}.json"
    run_dir = tmp_path / rebalancer
    done = subprocess.run(
        [
            str(REPO / "scripts" / "cosim"),
            "sumo",
            "--scenario",
            "manhattan",
            "--start-hour",
            "20",
            "--hours",
            "0.34",
            "--vehicles",
            "25",
            "--interval-s",
            "300",
            "--bbox",
            *MIDTOWN,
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
    assert "sumo manhattan" in done.stderr  # progress lines
    return json.loads(out.read_text())


def test_the_policys_advice_reaches_sumo_and_sumos_dispatcher_still_serves(tmp_path):
    r = cosim(tmp_path, "rl")
    assert (r["simulator"], r["scenario"], r["rebalancer"]) == (
        "sumo",
        "manhattan",
        "rl",
    )
    assert r["version"].startswith("SUMO 1.28")
    assert r["seed"] == 0  # the default, recorded with the KPIs
    # Snapshots reach the service, one a simulated minute: from 20:00 to 20:20:24 and the 30
    # minutes of the drain, 20:00 to 20:50 inclusive.
    assert r["service"]["snapshots_accepted"] == 51
    # The advice arrives at the webhook every 5 minutes (and at the first snapshot).
    a = r["advice"]
    assert a["issued"] == r["service"]["advice_issued"] >= 10
    assert a["delivered"] == a["issued"] == r["service"]["advice_delivered"]
    assert a["rebalancing_requests"] > 0
    # Taxis are sent, some reach the advice's cells; SUMO's dispatcher serves riders.
    assert 0 < a["vehicles_sent"] <= a["rebalancing_requests"]
    assert a["arrived"] > 0
    # SUMO's own records: every rider in tripinfo, waits from SUMO.
    assert r["requests"] > 20 and 0 < r["picked_up"] <= r["requests"]
    assert 0 < r["mean_pickup_wait_min"] < 15
    assert r["empty_km"] > 0 and r["total_km"] > r["empty_km"]
    # Every rider is in SUMO's tripinfo, or cancelled by the bridge after 30 minutes unassigned.
    trips = ET.parse(Path(r["run_dir"]) / "tripinfo.xml").getroot()
    riders = {p.get("id") for p in trips.iter("personinfo")}
    assert r["picked_up"] <= len(riders) <= r["requests"]


def test_without_rebalancing_nothing_is_sent_and_sumo_serves_alone(tmp_path):
    r = cosim(tmp_path, "none")
    a = r["advice"]
    assert a["issued"] == a["delivered"] >= 10
    assert a["rebalancing_requests"] == a["vehicles_sent"] == 0
    assert r["picked_up"] > 20


def test_rl_lookahead_checks_sumos_taxis_with_where_each_busy_taxi_frees_up(tmp_path):
    r = cosim(tmp_path, "rl-lookahead")
    a = r["advice"]
    assert a["issued"] == a["delivered"] >= 10
    outcomes = r["service"]["lookahead"]
    # Every interval's decision has its outcome, and every busy taxi of SUMO's snapshots says
    # where it becomes free (its last stop): none goes unchecked for want of it.
    assert sum(outcomes.values()) == a["issued"], outcomes
    assert outcomes["no_free_at"] == outcomes["failed"] == outcomes["no_history"] == 0
    assert outcomes["no_network"] == 0
    assert r["picked_up"] > 20
