"""What every simulator bridge shares: the real `fleetrl serve` as a child process, the webhook
that receives its advice as an operator's dispatcher would, snapshots, the pool of rebalancing
requests waiting for a vehicle, nearest-vehicle matching and the KPI file.

A bridge (integrations/hive/bridge.py, integrations/sumo/...) supplies the simulator's side
through `Simulator`: read the fleet and the waiting requests, step a minute, send a vehicle to a
point, and report the simulator's own records. `run()` is the loop.
"""

from __future__ import annotations

import json
import math
import os
import secrets
import subprocess
import sys
import threading
import time
import urllib.request
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Protocol

REPO = Path(__file__).resolve().parents[2]
REBALANCERS = ("none", "rl", "plus-one", "t-sar", "mcf", "auto", "rl-lookahead")
# `fleetrl_lookahead_decisions_total`'s outcomes (src/service/lookahead.rs).
LOOKAHEAD_OUTCOMES = (
    "kept",
    "held",
    "nothing_asked",
    "fleet_free",
    "no_network",
    "no_history",
    "no_free_at",
    "failed",
)


@dataclass(frozen=True)
class Vehicle:
    id: str
    lat: float
    lon: float
    free: bool
    """Free as the simulator's own dispatcher sees it (it may assign it to a rider)."""
    sendable: bool
    """Free and parked: a rebalancing request may send it."""
    free_at: tuple[float, float] | None = None
    """A busy vehicle: where it becomes free, (lat, lon) (the snapshot's `free_at`, which
    `rl-lookahead` needs of every busy vehicle)."""


@dataclass(frozen=True)
class Waiting:
    id: str
    lat: float
    lon: float
    passengers: int
    requested_at: float
    dest_lat: float | None = None
    dest_lon: float | None = None


@dataclass
class Pending:
    """One rebalancing request of an advice, until a vehicle is sent or its interval ends."""

    id: str
    lat: float
    lon: float
    expires_at: float
    cell: int


@dataclass
class Sent:
    vehicle: str
    request: str
    at: float
    cell: int
    arrived: bool = False


class Simulator(Protocol):
    name: str
    version: str
    scenario: str

    def now(self) -> float: ...
    def done(self) -> bool: ...
    def fleet(self) -> list[Vehicle]: ...
    def waiting(self) -> list[Waiting]: ...
    def send(self, vehicle: str, lat: float, lon: float) -> bool: ...
    def step(self) -> None: ...
    def kpis(self) -> dict: ...
    def dispatched_after(self, sent: list[Sent]) -> int: ...
    def close(self) -> None: ...


def haversine_m(lat1: float, lon1: float, lat2: float, lon2: float) -> float:
    p1, p2 = math.radians(lat1), math.radians(lat2)
    dp, dl = p2 - p1, math.radians(lon2 - lon1)
    a = math.sin(dp / 2) ** 2 + math.cos(p1) * math.cos(p2) * math.sin(dl / 2) ** 2
    return 2 * 6_371_000 * math.asin(math.sqrt(a))


class Webhook:
    """The operator's dispatcher endpoint on loopback: takes each advice POST (JSON), keeps it by
    its Idempotency-Key (a retry's copy is ignored) and answers 200."""

    def __init__(self) -> None:
        self.advice: dict[str, dict] = {}
        self.lock = threading.Lock()
        hook = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self) -> None:
                length = int(self.headers.get("content-length", "0"))
                body = self.rfile.read(length)
                key = self.headers.get("idempotency-key", "")
                try:
                    advice = json.loads(body)
                except json.JSONDecodeError:
                    self.send_response(400)
                    self.end_headers()
                    return
                with hook.lock:
                    hook.advice.setdefault(key, advice)
                self.send_response(200)
                self.send_header("content-length", "2")
                self.end_headers()
                self.wfile.write(b"{}")

            def log_message(self, *args) -> None:
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}/rebalancing"
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    def wait_for(self, key: str, timeout_s: float = 10.0) -> dict | None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                if key in self.advice:
                    return self.advice[key]
            time.sleep(0.005)
        return None

    def close(self) -> None:
        self.server.shutdown()


@dataclass
class ServiceConfig:
    rebalancer: str
    bbox: tuple[float, float, float, float]
    network: Path | None
    model: Path
    run_dir: Path
    interval_s: int = 1800
    seed: int = 0
    """Seed of the service's G^-1 (where in a cell each rebalancing request lands)."""
    history: list[dict] = field(default_factory=list)
    """Record-log lines of earlier days (the forecast's history)."""
    divert_rebalancing: bool = True
    """Whether the simulator's dispatcher may send a repositioning vehicle to a rider on the
    way, as the service's replays (`auto`) model it: HIVE's and SUMO's both do."""


class Service:
    """`fleetrl serve` as a child process: snapshot clock, this run's area, network and
    rebalancer, the webhook as its dispatcher."""

    def __init__(self, cfg: ServiceConfig, dispatcher_url: str, binary: Path) -> None:
        cfg.run_dir.mkdir(parents=True, exist_ok=True)
        record_log = cfg.run_dir / "record.jsonl"
        with record_log.open("w") as f:
            for line in cfg.history:
                f.write(json.dumps(line) + "\n")
        toml = [
            'listen = "127.0.0.1:0"',
            f'dispatcher = "{dispatcher_url}"',
            'clock = "snapshot"',
            f'rebalancer = "{cfg.rebalancer}"',
            f"rebalance_interval_s = {cfg.interval_s}",
            f"seed = {cfg.seed}",
            f"bbox = [{', '.join(repr(x) for x in cfg.bbox)}]",
            f'model = "{cfg.model.resolve()}"',
            f'audit_log = "{(cfg.run_dir / "audit.jsonl").resolve()}"',
            f'record_log = "{record_log.resolve()}"',
            "drain_s = 0.0",
            "max_vehicles = 200000",
            "max_requests = 200000",
            "max_body_bytes = 67108864",
            f"divert_rebalancing = {str(cfg.divert_rebalancing).lower()}",
        ]
        if cfg.network is not None:
            toml.append(f'network = "{cfg.network.resolve()}"')
        conf = cfg.run_dir / "fleetrl.toml"
        conf.write_text("\n".join(toml) + "\n")
        self.token = secrets.token_hex(16)
        env = {
            **os.environ,
            "FLEETRL_TOKEN": self.token,
            "RUST_LOG": "warn,fleetrl=info",
        }
        self.log = (cfg.run_dir / "service.log").open("w")
        self.proc = subprocess.Popen(
            [str(binary), "serve", "--config", str(conf)],
            env=env,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.base = self._read_address()
        threading.Thread(target=self._drain, daemon=True).start()

    def _read_address(self) -> str:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.log.write(line)
            if "serving on http://" in line:
                return (
                    "http://"
                    + line.split("serving on http://", 1)[1].strip().split()[0]
                )
        raise RuntimeError(
            f"fleetrl serve stopped before serving (exit {self.proc.wait()}); see {self.log.name}"
        )

    def _drain(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.log.write(line)
        self.log.flush()

    def post(self, path: str, body: dict) -> dict:
        req = urllib.request.Request(
            self.base + path,
            data=json.dumps(body).encode(),
            headers={
                "content-type": "application/json",
                "authorization": f"Bearer {self.token}",
            },
            method="POST",
        )
        try:
            with urllib.request.urlopen(req, timeout=30) as resp:
                return json.loads(resp.read())
        except urllib.error.HTTPError as e:
            raise RuntimeError(f"{path}: {e.code} {e.read().decode()}") from e

    def get(self, path: str) -> str:
        with urllib.request.urlopen(self.base + path, timeout=30) as resp:
            return resp.read().decode()

    def metric(self, name: str) -> float:
        for line in self.get("/metrics").splitlines():
            if line.startswith(name + " "):
                return float(line.rsplit(" ", 1)[1])
        return 0.0

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()


@dataclass
class Grid:
    """The service's grid (`GET /v1/area`): cell of a point, row-major from the south-west."""

    bbox: tuple[float, float, float, float]
    nx: int
    ny: int

    def cell(self, lat: float, lon: float) -> int:
        lat0, lon0, lat1, lon1 = self.bbox
        ix = min(self.nx - 1, max(0, int((lon - lon0) / (lon1 - lon0) * self.nx)))
        iy = min(self.ny - 1, max(0, int((lat - lat0) / (lat1 - lat0) * self.ny)))
        return iy * self.nx + ix


@dataclass
class Tally:
    issued: int = 0
    delivered: int = 0
    rebalancing_requests: int = 0
    vehicles_sent: int = 0
    expired: int = 0
    arrived: int = 0


def snapshot(sim: Simulator, fleet: list[Vehicle]) -> dict:
    requests = []
    for r in sim.waiting():
        req = {
            "id": r.id,
            "lat": r.lat,
            "lon": r.lon,
            "passengers": max(1, r.passengers),
            "requested_at": r.requested_at,
        }
        if r.dest_lat is not None and r.dest_lon is not None:
            req["destination"] = {"lat": r.dest_lat, "lon": r.dest_lon}
        requests.append(req)
    vehicles = []
    for v in fleet:
        veh = {
            "id": v.id,
            "lat": v.lat,
            "lon": v.lon,
            "status": "free" if v.free else "occupied",
            "capacity": 4,
        }
        if not v.free and v.free_at is not None:
            veh["free_at"] = {"lat": v.free_at[0], "lon": v.free_at[1]}
        vehicles.append(veh)
    return {"time": sim.now(), "vehicles": vehicles, "requests": requests}


def match(
    pending: list[Pending], fleet: list[Vehicle], busy: set[str]
) -> list[tuple[Pending, Vehicle]]:
    """Each pending request, oldest first, gets the nearest sendable vehicle not sent yet: the
    way a greedy dispatcher serves a trip."""
    free = [v for v in fleet if v.sendable and v.id not in busy]
    out = []
    for p in pending:
        if not free:
            break
        best = min(free, key=lambda v: haversine_m(v.lat, v.lon, p.lat, p.lon))
        free.remove(best)
        out.append((p, best))
    return out


def run(
    sim: Simulator, service: Service, hook: Webhook, rebalancer: str, log=print
) -> dict:
    """Steps `sim` to its end: each minute a snapshot to the service, each advice received at the
    webhook into the pool, each pooled request to the nearest sendable vehicle, then a step."""
    started = time.monotonic()
    area = json.loads(service.get("/v1/area"))
    grid = Grid(tuple(area["bbox"]), area["nx"], area["ny"])
    tally = Tally()
    pool: list[Pending] = []
    sent: list[Sent] = []
    moving: dict[str, Sent] = {}
    last_hour = None
    while not sim.done():
        fleet = sim.fleet()
        answer = service.post("/v1/snapshots", snapshot(sim, fleet))
        now = sim.now()
        if answer.get("advice_id"):
            tally.issued += 1
            advice = hook.wait_for(answer["advice_id"])
            if advice is not None:
                tally.delivered += 1
                tally.rebalancing_requests += len(advice["requests"])
                tally.expired += len(pool)
                pool = [
                    Pending(
                        r["id"],
                        r["origin"]["lat"],
                        r["origin"]["lon"],
                        advice["expires_at"],
                        grid.cell(r["origin"]["lat"], r["origin"]["lon"]),
                    )
                    for r in advice["requests"]
                ]
        live = [p for p in pool if p.expires_at > now]
        tally.expired += len(pool) - len(live)
        pool = live
        # Arrivals: a sent vehicle seen in its target cell, free again.
        by_id = {v.id: v for v in fleet}
        for vid, s in list(moving.items()):
            v = by_id.get(vid)
            if v is None:
                continue
            if v.sendable and grid.cell(v.lat, v.lon) == s.cell:
                s.arrived = True
                tally.arrived += 1
                del moving[vid]
            elif not v.free:
                del moving[vid]  # taken by the simulator's dispatcher on the way
        for p, v in match(pool, fleet, set(moving)):
            if sim.send(v.id, p.lat, p.lon):
                s = Sent(v.id, p.id, now, p.cell)
                sent.append(s)
                moving[v.id] = s
                tally.vehicles_sent += 1
                pool.remove(p)
        sim.step()
        hour = int(now // 3600)
        if hour != last_hour:
            last_hour = hour
            k = sim.kpis()
            log(
                f"{sim.name} {sim.scenario} {rebalancer}: {time.strftime('%H:%M', time.gmtime(now))}"
                f"  requests {k['requests']}, picked up {k['picked_up']}, cancelled {k['cancelled']};"
                f" advice {tally.delivered}, vehicles sent {tally.vehicles_sent}"
                f"  ({time.monotonic() - started:.0f} s)"
            )
    tally.expired += len(pool)
    k = sim.kpis()
    served = {
        "snapshots_accepted": service.metric(
            'fleetrl_snapshots_total{result="accepted"}'
        ),
        "advice_issued": service.metric('fleetrl_advice_total{source="loop"}'),
        "advice_delivered": service.metric("fleetrl_advice_delivered_total"),
    }
    if rebalancer == "rl-lookahead":
        # What its check did with each interval's decision (and on-demand advice: none here).
        served["lookahead"] = {
            o: service.metric(f'fleetrl_lookahead_decisions_total{{outcome="{o}"}}')
            for o in LOOKAHEAD_OUTCOMES
        }
    return {
        "simulator": sim.name,
        "version": sim.version,
        "scenario": sim.scenario,
        "rebalancer": rebalancer,
        **k,
        "advice": {
            "issued": tally.issued,
            "delivered": tally.delivered,
            "rebalancing_requests": tally.rebalancing_requests,
            "vehicles_sent": tally.vehicles_sent,
            "arrived": tally.arrived,
            "expired_unserved": tally.expired,
            "sent_then_dispatched": sim.dispatched_after(sent),
        },
        "service": served,
        "wall_s": round(time.monotonic() - started, 1),
    }


def add_run_args(ap, seed_help: str) -> None:
    """The options every bridge takes: the rebalancer under test, the policy file, the
    interval, the seed, the KPI file and the run folder."""
    ap.add_argument("--rebalancer", choices=REBALANCERS, default="rl")
    ap.add_argument("--model", type=Path, default=REPO / "models" / "policy.onnx")
    ap.add_argument(
        "--interval-s", type=int, default=1800, help="rebalance interval, seconds"
    )
    ap.add_argument("--seed", type=int, default=0, help=seed_help)
    ap.add_argument("--json", type=Path, required=True, help="write the KPIs here")
    ap.add_argument(
        "--run-dir",
        type=Path,
        help="keep the run's files here (default: a temp folder)",
    )


def serve_and_run(sim: Simulator, cfg: ServiceConfig, binary: Path) -> dict:
    """The webhook and `fleetrl serve` for `cfg`, `run()` to the simulation's end, then all
    three closed whatever happened; progress goes to stderr."""
    hook = Webhook()
    service = Service(cfg, hook.url, binary)
    try:
        result = run(
            sim, service, hook, cfg.rebalancer, log=lambda m: print(m, file=sys.stderr)
        )
        return {**result, "seed": cfg.seed}
    finally:
        service.stop()
        hook.close()
        sim.close()


def write_result(path: Path, result: dict) -> None:
    """The KPI file, also printed."""
    text = json.dumps(result, indent=2)
    path.write_text(text + "\n")
    print(text)


def fleetrl_binary() -> Path:
    """The release binary, built when missing or older than the sources (cargo is incremental)."""
    subprocess.run(
        ["cargo", "build", "--release", "--quiet", "--bin", "fleetrl"],
        cwd=REPO,
        check=True,
        stdout=sys.stderr,
    )
    return REPO / "target" / "release" / "fleetrl"
