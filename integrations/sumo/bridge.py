"""Eclipse SUMO's taxis, in microscopic traffic, steered by the live fleetrl service through
SUMO's own taxi dispatcher.

    integrations/sumo/bridge.py --scenario manhattan --hours 2 --rebalancer rl --json out.json

The bundled Manhattan network (OSMnx JSON) becomes a SUMO network with `netconvert`
(`build_network`); the bundled day's requests in the window become persons with taxi rides;
the taxis start parked on edges out of seeded random nodes, as fleetrl's own runs place their
fleet. SUMO's `greedy` taxi dispatch serves the riders every minute. Each simulated minute the
bridge posts the taxi fleet and the open reservations to the real `fleetrl serve` as a snapshot,
receives the advice at its webhook as an operator's dispatcher would, and sends the nearest
idle parked taxi to each rebalancing request's point, on the nearest edge a taxi can stop on:
`changeTarget`, a parking stop halfway along the edge, `resume` (the one repositioning that
moves an idle taxi: `../shared/FACTS.md`). SUMO's dispatcher may take it on the way. Waits,
service and empty km come from SUMO's own `tripinfo` output.

Choices:
- free: taxi state 0 (empty) in `device.taxi.state`; sendable: free and stopped (parked);
- a busy taxi's `free_at` (what `rl-lookahead` needs): its last stop, the last drop-off SUMO's
  dispatch gave it (where it is, without one);
- a rider waiting: a reservation not yet picked up (`getTaxiReservations(0)`, state without 8);
- a rider no taxi is assigned to within `--max-wait-min` (30) cancels (the bridge removes the
  person), as fleetrl's simulator fails a request still waiting for assignment then;
- the run drains: after the window, no new riders, `--max-wait-min` more minutes, as fleetrl's
  simulator runs on after its horizon;
- the wait until pick-up: `waitingTime` of the ride in `tripinfo` (request to boarding), over
  the riders picked up; the rider's wait also counts each cancelled rider until it cancelled,
  as fleetrl scores a failed request, and the served share stands beside them;
- empty km: each taxi's `routeLength` minus its `occupiedDistance`.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import random
import subprocess
import sys
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "common"))

import fleetrl_bridge as fb

SCENARIOS = {
    "manhattan": (
        fb.REPO / "data" / "manhattan" / "manhattan_network.json",
        fb.REPO / "data" / "manhattan" / "nyc_20k.csv",
    ),
}
# The busiest two hours of the bundled Manhattan day (2014-12-21, a Sunday): 20:00-22:00, 4,778
# of its 19,979 requests (1,676 and 3,102).
DEFAULT_START_HOUR = 20.0
DEFAULT_VEHICLES = 400


def sumo_home() -> Path:
    import sumo

    return Path(sumo.SUMO_HOME)


def build_network(osmnx_json: Path, out_dir: Path, bbox=None) -> Path:
    """The OSMnx node-link JSON as a SUMO network (`netconvert`, UTM projection, one lane a
    link, speed = length / travel_time); with `bbox` (min_lat, min_lon, max_lat, max_lon) only
    the nodes inside it and the links between them."""
    g = json.loads(osmnx_json.read_text())
    keep = {
        n["id"]
        for n in g["nodes"]
        if bbox is None
        or (bbox[0] <= n["y"] <= bbox[2] and bbox[1] <= n["x"] <= bbox[3])
    }
    nodes = ET.Element("nodes")
    for n in g["nodes"]:
        if n["id"] in keep:
            ET.SubElement(
                nodes, "node", id=f"n{n['id']}", x=repr(n["x"]), y=repr(n["y"])
            )
    edges = ET.Element("edges")
    seen: dict[tuple, int] = {}
    for link in g["links"]:
        u, v = link["source"], link["target"]
        if u not in keep or v not in keep or u == v:
            continue
        k = seen.get((u, v), 0)
        seen[(u, v)] = k + 1
        length = max(float(link["length"]), 1.0)
        t = float(link.get("travel_time") or 0.0)
        speed = length / t if t > 0.5 else float(link.get("speed_kph", 25.0)) / 3.6
        ET.SubElement(
            edges,
            "edge",
            id=f"e{u}_{v}_{k}",
            attrib={"from": f"n{u}", "to": f"n{v}"},
            numLanes="1",
            speed=f"{min(speed, 30.0):.2f}",
            length=f"{length:.2f}",
        )
    out_dir.mkdir(parents=True, exist_ok=True)
    nod, edg = out_dir / "net.nod.xml", out_dir / "net.edg.xml"
    ET.ElementTree(nodes).write(nod)
    ET.ElementTree(edges).write(edg)
    net = out_dir / "net.net.xml"
    netconvert = sumo_home() / "bin" / "netconvert"
    subprocess.run(
        [
            str(netconvert),
            "--node-files",
            str(nod),
            "--edge-files",
            str(edg),
            "--proj.utm",
            "--keep-edges.components",
            "1",
            "--no-warnings",
            "-o",
            str(net),
        ],
        check=True,
        stdout=subprocess.DEVNULL,
    )
    return net


def read_requests(path: Path, start_s: float, end_s: float) -> list[dict]:
    out = []
    with path.open(encoding="utf-8-sig") as f:
        for row in csv.DictReader(f):
            clock = row["departure_time"][11:19]
            h, m, s = (int(x) for x in clock.split(":"))
            t = h * 3600 + m * 60 + s
            if start_s <= t < end_s:
                out.append(
                    {
                        "id": row["request_id"],
                        "t": float(t),
                        "o": (float(row["o_lat"]), float(row["o_lon"])),
                        "d": (float(row["d_lat"]), float(row["d_lon"])),
                    }
                )
    return out


class Snapper:
    """The nearest edge a taxi can stop on, for a lat/lon (sumolib with rtree)."""

    def __init__(self, net) -> None:
        self.net = net
        self.ok = {
            e.getID()
            for e in net.getEdges()
            if e.allows("taxi") and e.getLength() >= 10.0 and e.getFunction() == ""
        }

    def edge(self, lat: float, lon: float, radius: float = 150.0) -> str | None:
        x, y = self.net.convertLonLat2XY(lon, lat)
        r = radius
        while r <= 2_000.0:
            near = [
                (d, e.getID())
                for e, d in self.net.getNeighboringEdges(x, y, r)
                if e.getID() in self.ok
            ]
            if near:
                return min(near)[1]
            r *= 2
        return None


def write_demand(
    out: Path,
    net,
    snapper: Snapper,
    requests: list[dict],
    vehicles: int,
    begin_s: float,
    seed: int,
) -> int:
    """Persons with taxi rides and the taxis (parked at seeded random nodes' out-edges)."""
    rng = random.Random(seed)
    root = ET.Element("routes")
    vt = ET.SubElement(root, "vType", id="taxi", vClass="taxi")
    ET.SubElement(vt, "param", key="has.taxi.device", value="true")
    starts = [
        e for n in net.getNodes() for e in n.getOutgoing() if e.getID() in snapper.ok
    ]
    for i in range(vehicles):
        e = rng.choice(starts)
        v = ET.SubElement(
            root,
            "vehicle",
            id=f"taxi{i}",
            type="taxi",
            depart=f"{begin_s:.1f}",
            departPos="0",
            line="taxi",
        )
        ET.SubElement(v, "route", edges=e.getID())
        ET.SubElement(
            v,
            "stop",
            lane=f"{e.getID()}_0",
            endPos=f"{e.getLength() / 2:.1f}",
            triggered="true",
            parking="true",
        )
    persons = 0
    for r in requests:
        o, d = snapper.edge(*r["o"]), snapper.edge(*r["d"])
        if o is None or d is None or o == d:
            continue
        p = ET.SubElement(root, "person", id=f"p{r['id']}", depart=f"{r['t']:.1f}")
        ET.SubElement(p, "ride", attrib={"from": o, "to": d, "lines": "taxi"})
        persons += 1
    ET.ElementTree(root).write(out)
    return persons


class Sumo:
    """The `fb.Simulator` side of SUMO, over TraCI."""

    name = "sumo"

    def __init__(
        self,
        scenario: str,
        net_file: Path,
        snapper: Snapper,
        routes: Path,
        run_dir: Path,
        begin_s: float,
        end_s: float,
        max_wait_s: float,
    ) -> None:
        import traci

        self.traci = traci
        self.scenario = scenario
        self.net, self.snapper = snapper.net, snapper
        # Riders come until end_s; the run drains for max_wait_s more.
        self.end, self.max_wait_s = end_s + max_wait_s, max_wait_s
        self.cancelled: dict[str, float] = {}
        self.tripinfo = run_dir / "tripinfo.xml"
        self.closed = False
        self.final: dict | None = None
        self.picked: set[str] = set()
        self.seen: set[str] = set()
        cmd = [
            str(sumo_home() / "bin" / "sumo"),
            "-n",
            str(net_file),
            "-r",
            str(routes),
            "--begin",
            str(int(begin_s)),
            "--device.taxi.dispatch-algorithm",
            "greedy",
            "--device.taxi.idle-algorithm",
            "stop",
            "--device.taxi.dispatch-period",
            "60",
            "--routing-algorithm",
            "CH",
            "--tripinfo-output",
            str(self.tripinfo),
            "--tripinfo-output.write-unfinished",
            "--no-step-log",
            "--no-warnings",
            "--seed",
            "0",
        ]
        traci.start(cmd)
        self.version = traci.getVersion()[1]

    def now(self) -> float:
        return float(self.traci.simulation.getTime())

    def done(self) -> bool:
        return self.closed or self.now() >= self.end

    def _latlon(self, x: float, y: float) -> tuple[float, float]:
        lon, lat = self.net.convertXY2LonLat(x, y)
        return lat, lon

    def fleet(self) -> list[fb.Vehicle]:
        v = self.traci.vehicle
        out = []
        for t in self.traci.vehicle.getTaxiFleet(-1):
            state = int(v.getParameter(t, "device.taxi.state") or 0)
            lat, lon = self._latlon(*v.getPosition(t))
            free = state == 0
            free_at = None if free else self.free_at(t) or (lat, lon)
            out.append(fb.Vehicle(t, lat, lon, free, free and v.isStopped(t), free_at))
        return out

    def free_at(self, t: str) -> tuple[float, float] | None:
        """Where busy taxi `t` becomes free: its last stop (the last drop-off SUMO's dispatch
        gave it), or `None` without one."""
        stops = self.traci.vehicle.getStops(t)
        if not stops:
            return None
        last = stops[-1]
        edge = self.traci.lane.getEdgeID(last.lane)
        lon, lat = self.traci.simulation.convert2D(edge, last.endPos, 0, toGeo=True)
        return lat, lon

    def waiting(self) -> list[fb.Waiting]:
        out = []
        for r in self.traci.person.getTaxiReservations(0):
            for p in r.persons:
                self.seen.add(p)
            if r.state & 8:
                self.picked.update(r.persons)
                continue
            x, y = self.traci.simulation.convert2D(r.fromEdge, max(0.0, r.departPos))
            dx, dy = self.traci.simulation.convert2D(r.toEdge, max(0.0, r.arrivalPos))
            lat, lon = self._latlon(x, y)
            dlat, dlon = self._latlon(dx, dy)
            out.append(
                fb.Waiting(
                    r.id, lat, lon, len(r.persons), float(r.reservationTime), dlat, dlon
                )
            )
        return out

    def send(self, vehicle: str, lat: float, lon: float) -> bool:
        edge = self.snapper.edge(lat, lon)
        if edge is None:
            return False
        v = self.traci.vehicle
        length = self.net.getEdge(edge).getLength()
        try:
            v.changeTarget(vehicle, edge)
            v.setStop(vehicle, edge, pos=length / 2, laneIndex=0, flags=1 | 2)
            v.resume(vehicle)
        except self.traci.TraCIException:
            return False
        return True

    def step(self) -> None:
        self.cancel_overdue()
        self.traci.simulationStep(self.now() + 60.0)

    def cancel_overdue(self) -> None:
        """Riders with no taxi assigned after max_wait_s leave (state 1 new, 2 retrieved)."""
        now = self.now()
        for r in self.traci.person.getTaxiReservations(0):
            if r.state & (4 | 8) or now - r.reservationTime < self.max_wait_s:
                continue
            for p in r.persons:
                if p in self.cancelled:
                    continue
                try:
                    self.traci.person.remove(p)
                except self.traci.TraCIException:
                    continue
                self.cancelled[p] = now - r.reservationTime

    def _finish(self) -> None:
        self.close()  # SUMO writes the unfinished riders' tripinfo as it closes
        self.final = self._records()

    def _records(self) -> dict:
        root = ET.parse(self.tripinfo).getroot()
        served_waits, waits = [], list(self.cancelled.values())
        pickups: list[tuple[str, float]] = []
        for p in root.iter("personinfo"):
            if p.get("id") in self.cancelled:
                continue
            for ride in p.iter("ride"):
                w = float(ride.get("waitingTime", "0"))
                if ride.get("vehicle", "NULL") in ("NULL", ""):
                    # Still waiting when the drain ended: counted as cancelled, as waited.
                    waits.append(min(w, self.max_wait_s))
                else:
                    served_waits.append(w)
                    waits.append(w)
                    pickups.append(
                        (ride.get("vehicle"), float(ride.get("depart", "0")))
                    )
        served = len(served_waits)
        unserved = len(waits) - served
        pickup_waits = sorted(waits)
        total_m = empty_m = 0.0
        for t in root.iter("tripinfo"):
            if not t.get("id", "").startswith("taxi"):
                continue
            length = float(t.get("routeLength", "0"))
            taxi = t.find("taxi")
            occupied = (
                float(taxi.get("occupiedDistance", "0")) if taxi is not None else 0.0
            )
            total_m += length
            empty_m += max(0.0, length - occupied)
        n = served + unserved
        self.pickups = pickups
        return {
            "requests": n,
            "picked_up": served,
            "cancelled": unserved,
            "share_served": round(served / n, 4) if n else 0.0,
            "mean_pickup_wait_min": round(sum(served_waits) / served / 60, 4)
            if served
            else None,
            "mean_rider_wait_min": round(sum(waits) / n / 60, 4) if n else None,
            "p95_rider_wait_min": round(pickup_waits[int(0.95 * (n - 1))] / 60, 2)
            if n
            else None,
            "empty_km": round(empty_m / 1000, 2),
            "total_km": round(total_m / 1000, 2),
        }

    def kpis(self) -> dict:
        if self.done():
            if self.final is None:
                self._finish()
            return self.final
        return {
            "requests": len(self.seen),
            "picked_up": len(self.picked),
            "cancelled": len(self.cancelled),
        }

    def dispatched_after(self, sent: list[fb.Sent]) -> int:
        if self.final is None:
            self._finish()
        first = {}
        for s in sent:
            first.setdefault(s.vehicle, s.at)
        return len({v for v, t in self.pickups if v in first and t > first[v]})

    def close(self) -> None:
        if not self.closed:
            self.traci.close()
            self.closed = True


def network_bbox(net, margin_deg: float = 0.002) -> tuple[float, float, float, float]:
    (x0, y0), (x1, y1) = net.getBoundary()[:2], net.getBoundary()[2:]
    lon0, lat0 = net.convertXY2LonLat(x0, y0)
    lon1, lat1 = net.convertXY2LonLat(x1, y1)
    return (lat0 - margin_deg, lon0 - margin_deg, lat1 + margin_deg, lon1 + margin_deg)


def osmnx_subset(src: Path, bbox, out: Path) -> Path:
    """The bundled OSMnx JSON cut to `bbox`: the service's network for a cut SUMO network."""
    g = json.loads(src.read_text())
    keep = {
        n["id"]
        for n in g["nodes"]
        if bbox[0] <= n["y"] <= bbox[2] and bbox[1] <= n["x"] <= bbox[3]
    }
    g["nodes"] = [n for n in g["nodes"] if n["id"] in keep]
    g["links"] = [l for l in g["links"] if l["source"] in keep and l["target"] in keep]
    out.write_text(json.dumps(g))
    return out


def history_lines(requests: list[dict], seed: int, share: float = 0.5) -> list[dict]:
    """One earlier day for the service's forecast: a seeded `share` of the window's requests one
    day back (the HIVE bridge's construction; it flatters the forecast readers)."""
    rng = random.Random(seed)
    return [
        {
            "request": {
                "id": f"history-{r['id']}",
                "requested_at": r["t"] - 86_400.0,
                "origin": {"lat": r["o"][0], "lon": r["o"][1]},
                "destination": {"lat": r["d"][0], "lon": r["d"][1]},
                "passengers": 1,
            }
        }
        for r in requests
        if rng.random() < share
    ]


def in_area(
    requests: list[dict], osmnx_json: Path, margin_m: float = 500.0
) -> list[dict]:
    """The requests whose both ends lie within the network's box grown by `margin_m`: the rule
    fleetrl's importer applies (`import::hive_requests`), so both simulators serve the same
    riders."""
    nodes = json.loads(osmnx_json.read_text())["nodes"]
    lat0, lat1 = min(n["y"] for n in nodes), max(n["y"] for n in nodes)
    lon0, lon1 = min(n["x"] for n in nodes), max(n["x"] for n in nodes)
    dlat = margin_m / 111_195.0
    dlon = margin_m / (111_195.0 * math.cos(math.radians((lat0 + lat1) / 2)))

    def inside(p: tuple[float, float]) -> bool:
        return lat0 - dlat <= p[0] <= lat1 + dlat and lon0 - dlon <= p[1] <= lon1 + dlon

    return [r for r in requests if inside(r["o"]) and inside(r["d"])]


def write_requests_csv(
    path: Path, requests: list[dict], day_offset_s: float = 0.0
) -> None:
    """Requests as a HIVE-style CSV (what `fleetrl eval --scenario files` reads), for fleetrl's
    own simulator on the same requests: the sim-to-real comparison."""
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            [
                "request_id",
                "o_lat",
                "o_lon",
                "d_lat",
                "d_lon",
                "departure_time",
                "passengers",
            ]
        )
        for r in requests:
            t = int(r["t"] + day_offset_s) % 86_400
            clock = f"{t // 3600:02}:{t % 3600 // 60:02}:{t % 60:02}"
            w.writerow([r["id"], *r["o"], *r["d"], f"2014-12-21 {clock}", 1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description="Eclipse SUMO's taxis steered by the live fleetrl service through SUMO's "
        "own greedy taxi dispatch; KPIs from SUMO's tripinfo.",
    )
    ap.add_argument("--scenario", choices=sorted(SCENARIOS), default="manhattan")
    ap.add_argument(
        "--vehicles",
        type=int,
        default=DEFAULT_VEHICLES,
        help="taxis (default: %(default)s)",
    )
    ap.add_argument(
        "--hours",
        type=float,
        default=2.0,
        help="simulated hours (default: %(default)s)",
    )
    ap.add_argument(
        "--start-hour",
        type=float,
        default=DEFAULT_START_HOUR,
        help="first hour of the window (default: %(default)s: 20:00-22:00 are the bundled "
        "Sunday's busiest two hours, 4,778 of its 19,979 requests)",
    )
    ap.add_argument(
        "--max-wait-min",
        type=float,
        default=30.0,
        help="a rider no taxi is assigned to within this cancels, as fleetrl fails a request "
        "then; the run drains this long after the window (default: %(default)s)",
    )
    ap.add_argument(
        "--bbox",
        type=float,
        nargs=4,
        metavar=("MIN_LAT", "MIN_LON", "MAX_LAT", "MAX_LON"),
        help="cut the network and the requests to this box (tests)",
    )
    fb.add_run_args(
        ap,
        seed_help="seeds the taxis' places, the history's sample and the service's G^-1",
    )
    a = ap.parse_args(argv)
    if a.vehicles < 1:
        ap.error("--vehicles must be at least 1")
    if a.hours <= 0:
        ap.error("--hours must be positive")
    if not 0 <= a.start_hour < 24:
        ap.error("--start-hour must be in [0, 24)")

    import sumolib

    a.json, a.model = a.json.resolve(), a.model.resolve()
    binary = fb.fleetrl_binary()
    run_dir = a.run_dir or Path(tempfile.mkdtemp(prefix=f"fleetrl-sumo-{a.scenario}-"))
    run_dir.mkdir(parents=True, exist_ok=True)
    net_json, requests_csv = SCENARIOS[a.scenario]
    if a.bbox:
        net_json = osmnx_subset(net_json, a.bbox, run_dir / "network.json")
    net_file = build_network(net_json, run_dir)
    net = sumolib.net.readNet(str(net_file))
    begin = a.start_hour * 3600.0
    end = min(86_400.0, begin + a.hours * 3600.0)
    requests = in_area(read_requests(requests_csv, begin, end), net_json)
    if a.bbox:
        inside = lambda p: (
            a.bbox[0] <= p[0] <= a.bbox[2] and a.bbox[1] <= p[1] <= a.bbox[3]
        )
        requests = [r for r in requests if inside(r["o"]) and inside(r["d"])]
    history = history_lines(requests, a.seed)
    # The same requests and history as CSVs, for `fleetrl eval` on fleetrl's own simulator.
    write_requests_csv(run_dir / "requests.csv", requests)
    sampled = {h["request"]["id"].removeprefix("history-") for h in history}
    write_requests_csv(
        run_dir / "history.csv", [r for r in requests if r["id"] in sampled]
    )
    routes = run_dir / "demand.rou.xml"
    snapper = Snapper(net)
    persons = write_demand(routes, net, snapper, requests, a.vehicles, begin, a.seed)
    print(
        f"sumo: {persons} riders, {a.vehicles} taxis, {a.hours} h from {a.start_hour:g}:00",
        file=sys.stderr,
    )
    sim = Sumo(
        a.scenario,
        net_file,
        snapper,
        routes,
        run_dir,
        begin,
        end,
        a.max_wait_min * 60.0,
    )
    cfg = fb.ServiceConfig(
        rebalancer=a.rebalancer,
        bbox=network_bbox(net),
        network=net_json,
        model=a.model,
        run_dir=run_dir,
        interval_s=a.interval_s,
        seed=a.seed,
        history=history,
    )
    result = fb.serve_and_run(sim, cfg, binary)
    result.update(
        vehicles=a.vehicles,
        start_hour=a.start_hour,
        hours=a.hours,
        interval_s=a.interval_s,
        run_dir=str(run_dir),
    )
    fb.write_result(a.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
