"""scripts/transfer_data.py: the squeezed Manhattan probe keeps its window's requests, in order,
at their times squeezed into 08:00-12:00."""

import csv
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "scripts"))

from transfer_data import manhattan_squeezed  # noqa: E402

HEADER = ["request_id", "o_lat", "o_lon", "d_lat", "d_lon", "departure_time", "passengers"]


def test_the_window_is_squeezed_into_the_morning_and_the_rest_left_out(tmp_path):
    times = ["07:59:59", "08:00:00", "12:00:00", "15:59:59", "16:00:00", "23:00:00"]
    src = tmp_path / "day.csv"
    with open(src, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(HEADER)
        for i, t in enumerate(times):
            w.writerow([i, 40.7, -74.0, 40.75, -73.99, f"2014-12-21 {t}", 1])
    n = manhattan_squeezed(tmp_path, "am", 8, 16, src=src)
    with open(tmp_path / "am.csv") as f:
        rows = list(csv.reader(f))
    assert rows[0] == HEADER
    # 8 h into 4: 08:00 stays, 12:00 is 10:00, 15:59:59 is 11:59:59.5, rounded down.
    assert [(r[0], r[5]) for r in rows[1:]] == [
        ("1", "2014-12-21 08:00:00"),
        ("2", "2014-12-21 10:00:00"),
        ("3", "2014-12-21 11:59:59"),
    ]
    assert n == 3
    # The evening as the history: 16:00 is 08:00, 23:00 is 11:30; the day is kept.
    manhattan_squeezed(tmp_path, "pm", 16, 24, src=src)
    with open(tmp_path / "pm.csv") as f:
        pm = [r[5] for r in list(csv.reader(f))[1:]]
    assert pm == ["2014-12-21 08:00:00", "2014-12-21 11:30:00"]
