#!/usr/bin/env python3
"""Builds the transfer table's held-out real days from the bundled data (stdlib only).

    scripts/transfer_data.py OUT_DIR

- ``chicago-north``: the tracts of Chicago's north side (lat 41.93..42.02, lon -87.72..-87.63,
  north of the chicago-loop box that training samples), linked where they touch, links 1.3 x
  the centroid distance at the median speed of the real taxi trips inside the box; the scored
  day is the box's trips of 2015-2016, its history (t-SAR's and the policy's forecast) the
  trips of 2013-2014: other years, never the scored day.
- ``manhattan-am`` / ``manhattan-pm``: the bundled Manhattan day's requests from 08:00 to 12:00
  and from 16:00 to 20:00, partial days on the bundled street network.
- ``manhattan-squeezed-am`` / ``manhattan-squeezed-history``: a probe of a forecast from a day
  of another shape (the model card's Limits), not a table row: the Manhattan day's requests of
  08:00-16:00 squeezed into 08:00-12:00 (twice the rate), and its 16:00-24:00 squeezed the same
  way as the history.
"""

import csv
import datetime
import json
import math
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "data"
NORTH = (41.93, 42.02, -87.72, -87.63)  # min_lat, max_lat, min_lon, max_lon
DETOUR = 1.3


def metres(lat0, lon0, lat1, lon1):
    k = math.cos(math.radians((lat0 + lat1) / 2))
    return math.hypot((lat1 - lat0) * 111_195.0, (lon1 - lon0) * 111_195.0 * k)


def inside(lat, lon, box=NORTH):
    return box[0] <= lat <= box[1] and box[2] <= lon <= box[3]


def num(x):
    try:
        return float(x)
    except ValueError:
        return None


def read_rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def chicago_north(out: Path) -> None:
    trips = []
    for r in read_rows(DATA / "chicago/taxi_trips_sample.csv"):
        p = [
            num(r[k])
            for k in (
                "pickup_latitude",
                "pickup_longitude",
                "dropoff_latitude",
                "dropoff_longitude",
            )
        ]
        secs = num(r["trip_seconds"]) or 0.0
        if None in p or not (inside(p[0], p[1]) and inside(p[2], p[3])):
            continue
        # Chicago local clock time stored as epoch seconds: read as UTC.
        start = datetime.datetime.fromtimestamp(
            int(r["trip_start_timestamp"]), datetime.UTC
        )
        trips.append((start, p, secs))
    speeds = [
        DETOUR * metres(*p) / s for _, p, s in trips if s >= 60 and metres(*p) >= 300
    ]
    speed = statistics.median(speeds)
    nodes = {}
    for r in read_rows(DATA / "chicago/tract_centroids.csv"):
        lat, lon = float(r["centroid_lat"]), float(r["centroid_lon"])
        if inside(lat, lon):
            nodes[r["geoid10"]] = (lat, lon)
    links = []
    for r in read_rows(DATA / "chicago/tract_adjacency.csv"):
        a, b = r["geoid_a"], r["geoid_b"]
        if a in nodes and b in nodes and float(r["shared_len_deg"]) > 1e-4:
            length = DETOUR * metres(*nodes[a], *nodes[b])
            for s, t in ((a, b), (b, a)):
                links.append(
                    {
                        "source": int(s),
                        "target": int(t),
                        "length": round(length, 1),
                        "travel_time": round(length / speed, 1),
                    }
                )
    graph = {
        "directed": True,
        "multigraph": False,
        "graph": {},
        "nodes": [{"id": int(k), "y": v[0], "x": v[1]} for k, v in nodes.items()],
        "links": links,
    }
    (out / "chicago-north-network.json").write_text(json.dumps(graph))
    days = {
        "scored": [t for t in trips if t[0].year >= 2015],
        "history": [t for t in trips if t[0].year < 2015],
    }
    for name, rows in days.items():
        with open(out / f"chicago-north-{name}.csv", "w", newline="") as f:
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
            for i, (start, p, _) in enumerate(sorted(rows, key=lambda t: t[0].time())):
                clock = start.strftime("%H:%M:%S")
                w.writerow([i, *p, f"2015-06-01 {clock}", 1])
    print(
        f"chicago-north: {len(nodes)} tracts, {len(links)} links, {speed * 3.6:.1f} km/h; "
        f"{len(days['scored'])} scored trips (2015-2016), {len(days['history'])} history "
        f"(2013-2014)"
    )


MANHATTAN_DAY = DATA / "manhattan/nyc_20k.csv"


def manhattan_requests(out: Path, name: str, src: Path, keep) -> int:
    """The requests of `src` that `keep` returns (a row, perhaps changed, or None to leave it
    out), in order, written to OUT/NAME.csv; how many."""
    with open(src) as f, open(out / f"{name}.csv", "w", newline="") as g:
        r, w = csv.reader(f), csv.writer(g)
        w.writerow(next(r))
        n = 0
        for row in r:
            kept = keep(row)
            if kept is not None:
                w.writerow(kept)
                n += 1
    return n


def manhattan_window(out: Path, name: str, h0: int, h1: int) -> None:
    n = manhattan_requests(
        out,
        name,
        MANHATTAN_DAY,
        lambda row: row if h0 <= int(row[5][11:13]) < h1 else None,
    )
    print(f"{name}: {n} requests, {h0:02}:00-{h1:02}:00")


def manhattan_squeezed(
    out: Path, name: str, h0: int, h1: int, src: Path = MANHATTAN_DAY
) -> int:
    """The requests of h0:00-h1:00 with their times squeezed linearly into 08:00-12:00 (to the
    second, rounded down), written to OUT/NAME.csv; how many."""

    def squeeze(row):
        t = datetime.datetime.strptime(row[5], "%Y-%m-%d %H:%M:%S")
        s = t.hour * 3600 + t.minute * 60 + t.second
        if not h0 * 3600 <= s < h1 * 3600:
            return None
        squeezed = 8 * 3600 + (s - h0 * 3600) * 4 // (h1 - h0)
        day = t.replace(hour=0, minute=0, second=0)
        row[5] = (day + datetime.timedelta(seconds=squeezed)).strftime(
            "%Y-%m-%d %H:%M:%S"
        )
        return row

    n = manhattan_requests(out, name, src, squeeze)
    print(f"{name}: {n} requests, {h0:02}:00-{h1:02}:00 squeezed into 08:00-12:00")
    return n


def main() -> None:
    out = Path(sys.argv[1])
    out.mkdir(parents=True, exist_ok=True)
    chicago_north(out)
    manhattan_window(out, "manhattan-am", 8, 12)
    manhattan_window(out, "manhattan-pm", 16, 20)
    manhattan_squeezed(out, "manhattan-squeezed-am", 8, 16)
    manhattan_squeezed(out, "manhattan-squeezed-history", 16, 24)


if __name__ == "__main__":
    main()
