"""scripts/speed-table's summary of a run's metrics.csv."""

import csv

import pytest

from speed_table import summarize


def write_metrics(path, rows):
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, ["iteration", "env_steps", "train_s", "sample_s", "learn_s", "val_s"])
        w.writeheader()
        w.writerows(rows)


def test_summarize_leaves_out_the_first_iterations_and_the_validation(tmp_path):
    metrics = tmp_path / "metrics.csv"
    # Iterations of 4,000 steps; the first two slow (start-up), a validation after the fourth.
    ends = [30.0, 40.0, 44.0, 48.0, 62.0, 66.0]
    vals = [0.0, 0.0, 0.0, 10.0, 0.0, 0.0]
    write_metrics(
        metrics,
        [
            {
                "iteration": i + 1,
                "env_steps": 4_000 * (i + 1),
                "train_s": ends[i],
                "sample_s": 1.0 + i,
                "learn_s": 2.0,
                "val_s": vals[i],
            }
            for i in range(6)
        ],
    )
    r = summarize(metrics)
    assert r["sample_s"] == 4.5  # the median of iterations 3..6
    assert r["learn_s"] == 2.0
    assert r["iteration_s"] == 4.0  # 4 s each once the validation's 10 s is left out
    assert r["steps_per_s"] == pytest.approx(12_000 / 22.0)
    write_metrics(metrics, [])
    with pytest.raises(SystemExit, match="needs at least 4 iterations"):
        summarize(metrics)
