"""NREL HIVE steered by the live fleetrl service through HIVE's own dispatcher.

    integrations/hive/bridge.py --scenario denver_downtown --rebalancer rl --json out.json

HIVE runs in process (its co-simulation API: load_scenario, crank, close). Each simulated minute
the bridge posts HIVE's fleet and waiting requests to the real `fleetrl serve` as a snapshot,
receives the advice at its webhook as an operator's dispatcher would, and serves each
rebalancing request the way a dispatcher serves a trip: the nearest idle vehicle gets a
RepositionInstruction to the road link at the request's point. Customers are left to HIVE's own
Dispatcher and ChargingFleetManager, which run after the bridge's generator each step, so they
win any vehicle both want. Every KPI comes from HIVE's own reports (pickup, cancel, add-request
and vehicle-move events).

Choices (docs/integrations.md):
- free: the states the scenario's dispatcher may assign (its `valid_dispatch_states`: Denver Idle
  and Repositioning; Manhattan also ReserveBase and ChargingBase); everything else, charging and
  queueing for a charger included, is occupied; OutOfService vehicles are left out;
- sendable: free and parked (Idle, or ReserveBase where the dispatcher takes vehicles from
  bases): never a vehicle that is charging or already moving;
- a busy vehicle's `free_at` (what `rl-lookahead` needs): its rider's destination, on the trip or
  on the way to the pick-up; else its route's end (a base, a station); else where it is;
- EV charging stays HIVE's: a charging instruction wins over a reposition in the same step;
- a point becomes a link through HIVE itself: `link_from_geoid(geo_to_h3(lat, lon, 15))`.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import random
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "common"))

import fleetrl_bridge as fb

SCENARIOS = {
    "denver_downtown": (
        "nrel.hive.resources.scenarios.denver_downtown",
        "denver_demo.yaml",
    ),
    "manhattan": ("nrel.hive.resources.scenarios.manhattan", "manhattan.yaml"),
}

PARKED = {"Idle", "ReserveBase"}


@dataclass
class Records:
    """HIVE's own reports, tallied as they are filed."""

    requests: int = 0
    picked_up: int = 0
    cancelled: int = 0
    wait_s: float = 0.0
    cancelled_wait_s: float = 0.0
    empty_km: float = 0.0
    total_km: float = 0.0


def make_handler(records: Records, pickups: list):
    from nrel.hive.model.sim_time import SimTime
    from nrel.hive.reporting.handler.handler import Handler
    from nrel.hive.reporting.report_type import ReportType

    class KpiHandler(Handler):
        def handle(self, reports, runner_payload) -> None:
            for r in reports:
                t = r.report_type
                if t == ReportType.ADD_REQUEST_EVENT:
                    records.requests += 1
                elif t == ReportType.PICKUP_REQUEST_EVENT:
                    records.picked_up += 1
                    wait = int(r.report["pickup_time"]) - int(r.report["request_time"])
                    records.wait_s += wait
                    pickups.append(
                        (str(r.report["vehicle_id"]), int(r.report["pickup_time"]))
                    )
                elif t == ReportType.CANCEL_REQUEST_EVENT:
                    records.cancelled += 1
                    # Both are SimTime strings in this report.
                    records.cancelled_wait_s += int(
                        SimTime.build(r.report["cancel_time"])
                    ) - int(SimTime.build(r.report["departure_time"]))
                elif t == ReportType.VEHICLE_MOVE_EVENT:
                    km = float(r.report["distance_km"])
                    records.total_km += km
                    if r.report["vehicle_state"] != "ServicingTrip":
                        records.empty_km += km

        def close(self, runner_payload) -> None:
            pass

    return KpiHandler()


def scenario_file(name: str) -> Path:
    import importlib.resources

    package, file = SCENARIOS[name]
    return Path(str(importlib.resources.files(package).joinpath(file)))


def write_run_scenario(
    name: str, run_dir: Path, hours: float | None, vehicles: int | None
) -> Path:
    """The bundled scenario with absolute input paths, its horizon cut to `hours` and its fleet
    resized to `vehicles` (rows of its own vehicles file, repeated in order with new ids)."""
    import yaml
    from nrel.hive.model.sim_time import SimTime

    src = scenario_file(name)
    conf = yaml.safe_load(src.read_text())
    folders = {
        "vehicles_file": "vehicles",
        "requests_file": "requests",
        "bases_file": "bases",
        "stations_file": "stations",
        "road_network_file": "road_network",
        "rate_structure_file": "service_prices",
        "charging_price_file": "charging_prices",
        "geofence_file": "geofence",
    }
    for key, folder in folders.items():
        if key in conf["input"]:
            conf["input"][key] = str(src.parent / folder / conf["input"][key])
    if vehicles is not None:
        with Path(conf["input"]["vehicles_file"]).open(encoding="utf-8-sig") as f:
            rows = list(csv.DictReader(f))
        out = run_dir / "vehicles.csv"
        with out.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0].keys()))
            w.writeheader()
            for i in range(vehicles):
                row = dict(rows[i % len(rows)])
                row["vehicle_id"] = f"v{i}"
                w.writerow(row)
        conf["input"]["vehicles_file"] = str(out)
    if hours is not None:
        start = SimTime.build(conf["sim"]["start_time"])
        end = SimTime.build(conf["sim"]["end_time"])
        conf["sim"]["end_time"] = int(min(end, start + int(hours * 3600)))
        conf["sim"]["start_time"] = int(start)
    conf["sim"]["sim_name"] = f"fleetrl_{name}"
    conf["sim"].setdefault("seed", 0)
    path = run_dir / f"{name}.yaml"
    path.write_text(yaml.safe_dump(conf))
    # Outputs: nothing written by HIVE but its run log; the KPIs come from the handler.
    (run_dir / ".hive.yaml").write_text(
        yaml.safe_dump(
            {
                "output_base_directory": str(run_dir / "hive-out"),
                "log_run": False,
                "log_states": False,
                "log_events": False,
                "log_kepler": False,
                "log_instructions": False,
                "log_stats": False,
                "log_station_capacities": False,
                "log_time_step_stats": False,
                "log_fleet_time_step_stats": False,
                "log_level": "WARNING",
                "verbose": False,
            }
        )
    )
    return path


class Hive:
    """The `fb.Simulator` side of HIVE."""

    name = "hive"

    def __init__(self, scenario: str, yaml_path: Path) -> None:
        import h3
        import nrel.hive
        import nrel.hive.app.hive_cosim as hc
        from nrel.hive.dispatcher.instruction_generator.charging_fleet_manager import (
            ChargingFleetManager,
        )
        from nrel.hive.dispatcher.instruction_generator.dispatcher import Dispatcher
        from nrel.hive.initialization.load import load_config

        self.h3, self.hc = h3, hc
        self.version = getattr(nrel.hive, "__version__", None) or _dist_version(
            "nrel.hive"
        )
        self.scenario = scenario
        cfg = load_config(yaml_path)
        self.end = int(cfg.sim.end_time)
        self.dispatch_states = {s.lower() for s in cfg.dispatcher.valid_dispatch_states}
        self.outbox: list = []

        def fleetrl_rebalancing(sim, env):
            out, self.outbox = tuple(self.outbox), []
            return out

        generators = (
            fleetrl_rebalancing,
            Dispatcher(cfg.dispatcher),
            ChargingFleetManager(cfg.dispatcher),
        )
        self.rp = hc.load_scenario(yaml_path, custom_instruction_generators=generators)
        self.records = Records()
        self.pickups: list[tuple[str, int]] = []
        self.rp.e.reporter.add_handler(make_handler(self.records, self.pickups))

    def now(self) -> float:
        return float(int(self.rp.s.sim_time))

    def done(self) -> bool:
        return int(self.rp.s.sim_time) >= self.end

    def fleet(self) -> list[fb.Vehicle]:
        out = []
        for v in self.rp.s.get_vehicles():
            state = v.vehicle_state.__class__.__name__
            if state == "OutOfService":
                continue
            lat, lon = self.h3.h3_to_geo(v.geoid)
            free = state.lower() in self.dispatch_states
            sendable = free and state in PARKED
            free_at = None if free else self.free_at(v, state)
            out.append(fb.Vehicle(str(v.id), lat, lon, free, sendable, free_at))
        return out

    def free_at(self, v, state: str) -> tuple[float, float]:
        """Where a busy vehicle becomes free: its rider's destination (on the trip, or on the
        way to the pick-up), else the end of its route (to a base or a station), else where it
        is (charging, queueing, parked at a base)."""
        vs = v.vehicle_state
        geoid = None
        if state == "ServicingTrip":
            geoid = vs.request.destination
        elif state == "DispatchTrip":
            r = self.rp.s.requests.get(vs.request_id)
            geoid = r.destination if r is not None else None
        if geoid is None:
            route = getattr(vs, "route", ())
            geoid = route[-1].end if route else v.geoid
        return self.h3.h3_to_geo(geoid)

    def waiting(self) -> list[fb.Waiting]:
        out = []
        for r in self.rp.s.get_requests():
            if r.dispatched_vehicle is not None:
                continue
            lat, lon = self.h3.h3_to_geo(r.origin)
            dlat, dlon = self.h3.h3_to_geo(r.destination)
            out.append(
                fb.Waiting(
                    str(r.id),
                    lat,
                    lon,
                    len(r.passengers),
                    float(int(r.departure_time)),
                    dlat,
                    dlon,
                )
            )
        return out

    def send(self, vehicle: str, lat: float, lon: float) -> bool:
        from nrel.hive.dispatcher.instruction.instructions import RepositionInstruction

        net = self.rp.s.road_network
        link = net.link_from_geoid(self.h3.geo_to_h3(lat, lon, net.sim_h3_resolution))
        if link is None:
            return False
        self.outbox.append(RepositionInstruction(vehicle, link.link_id))
        return True

    def step(self) -> None:
        self.rp = self.hc.crank(self.rp, 1, flush_events=True).runner_payload

    def kpis(self) -> dict:
        r = self.records
        served = r.picked_up / r.requests if r.requests else 0.0
        # The rider's wait, as fleetrl scores it: a cancelled request counts until it was dropped.
        riders = r.picked_up + r.cancelled
        return {
            "requests": r.requests,
            "picked_up": r.picked_up,
            "cancelled": r.cancelled,
            "share_served": round(served, 4),
            "mean_pickup_wait_min": round(r.wait_s / r.picked_up / 60, 4)
            if r.picked_up
            else None,
            "mean_rider_wait_min": round(
                (r.wait_s + r.cancelled_wait_s) / riders / 60, 4
            )
            if riders
            else None,
            "empty_km": round(r.empty_km, 2),
            "total_km": round(r.total_km, 2),
        }

    def dispatched_after(self, sent: list[fb.Sent]) -> int:
        first = {}
        for s in sent:
            first.setdefault(s.vehicle, s.at)
        return len({v for v, t in self.pickups if v in first and t > first[v]})

    def close(self) -> None:
        self.hc.close(self.rp)

    def requests_file(self) -> Path:
        return Path(self.rp.e.config.input_config.requests_file)


def _dist_version(name: str) -> str:
    from importlib.metadata import version

    return version(name)


def network_bbox(
    path: Path, margin_deg: float = 0.002
) -> tuple[float, float, float, float]:
    nodes = json.loads(path.read_text())["nodes"]
    lats = [n["y"] for n in nodes]
    lons = [n["x"] for n in nodes]
    return (
        min(lats) - margin_deg,
        min(lons) - margin_deg,
        max(lats) + margin_deg,
        max(lons) + margin_deg,
    )


def history(requests_csv: Path, share: float, seed: int) -> list[dict]:
    """One earlier day for the service's forecast: a seeded `share` of the scenario's own requests
    moved one day back, as record-log lines. HIVE's scenarios ship one day each; this is the
    paper's t-SAR construction (a sample of the same day's distribution), so it flatters the
    rebalancers that read a forecast (t-SAR, MCF, the policy's F_t) against +1."""
    from nrel.hive.model.sim_time import SimTime

    rng = random.Random(seed)
    lines = []
    with requests_csv.open(encoding="utf-8-sig") as f:
        for row in csv.DictReader(f):
            if rng.random() >= share:
                continue
            t = int(SimTime.build(row["departure_time"])) - 86_400
            lines.append(
                {
                    "request": {
                        "id": f"history-{row['request_id']}",
                        "requested_at": float(t),
                        "origin": {
                            "lat": float(row["o_lat"]),
                            "lon": float(row["o_lon"]),
                        },
                        "destination": {
                            "lat": float(row["d_lat"]),
                            "lon": float(row["d_lon"]),
                        },
                        "passengers": max(1, int(float(row["passengers"]))),
                    }
                }
            )
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description="NREL HIVE steered by the live fleetrl service through HIVE's own dispatcher.",
    )
    ap.add_argument("--scenario", choices=sorted(SCENARIOS), default="denver_downtown")
    ap.add_argument("--vehicles", type=int, help="fleet size (default: the scenario's)")
    ap.add_argument(
        "--hours", type=float, help="simulated hours from the start (default: all)"
    )
    ap.add_argument(
        "--history-share",
        type=float,
        default=0.5,
        help="share of the scenario's requests replayed as the day before, the forecast's history",
    )
    fb.add_run_args(
        ap,
        seed_help="seeds the service's G^-1 and the history's sample (HIVE itself runs with "
        "seed 0)",
    )
    a = ap.parse_args(argv)
    if a.vehicles is not None and a.vehicles < 1:
        ap.error("--vehicles must be at least 1")
    if a.hours is not None and a.hours <= 0:
        ap.error("--hours must be positive")

    a.json, a.model = a.json.resolve(), a.model.resolve()
    binary = fb.fleetrl_binary()
    run_dir = a.run_dir or Path(tempfile.mkdtemp(prefix=f"fleetrl-hive-{a.scenario}-"))
    run_dir.mkdir(parents=True, exist_ok=True)
    yaml_path = write_run_scenario(a.scenario, run_dir, a.hours, a.vehicles)
    os.chdir(run_dir)  # HIVE reads .hive.yaml from the working directory
    sim = Hive(a.scenario, yaml_path)
    network = Path(sim.rp.e.config.input_config.road_network_file)
    cfg = fb.ServiceConfig(
        rebalancer=a.rebalancer,
        bbox=network_bbox(network),
        network=network,
        model=a.model,
        run_dir=run_dir,
        interval_s=a.interval_s,
        seed=a.seed,
        history=history(sim.requests_file(), a.history_share, a.seed),
    )
    result = fb.serve_and_run(sim, cfg, binary)
    result["vehicles"] = len(sim.rp.s.get_vehicles())
    result["run_dir"] = str(run_dir)
    fb.write_result(a.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
