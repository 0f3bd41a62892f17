"""The command line with SUMO envs: training in SUMO (one simulation per worker process) and
evaluating a microtraffic model in SUMO with SUMO's drivers as the baseline column."""

from __future__ import annotations

import json
import re

from microtraffic.a3c import load_checkpoint
from microtraffic.cli import main


def test_training_in_sumo_runs_one_simulation_per_worker(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train", "sumo-roundabout", "--style", "--workers", "2", "--n-steps", "10",
                 "--frames", "400", "--seed", "0", "--out", str(out), "--no-progress"]) == 0
    text = capsys.readouterr().out
    frames = int(re.search(r"done: (\d+) frames", text).group(1))
    assert frames >= 400
    data = load_checkpoint(out / "checkpoint.pt")
    assert data["meta"]["env"]["name"] == "sumo-roundabout"
    assert data["counters"]["updates"] >= 400 // 10  # a push per 10-step segment
    assert set(data["nets"]) == {"car"}  # load_checkpoint also checked the weights are finite


def test_evaluate_a_microtraffic_model_in_sumo_with_sumo_drivers_as_baseline(tmp_path, capsys):
    report = tmp_path / "report"
    assert main(["evaluate", "--pretrained", "--env-name", "sumo-roundabout", "--steps", "120",
                 "--sweep", "aggressiveness=0.5", "--report", str(report)]) == 0
    capsys.readouterr()
    data = json.loads((report / "metrics.json").read_text())
    assert data["meta"]["env"] == "sumo-roundabout"
    rows = data["sweeps"]["aggressiveness"]
    assert set(rows) == {"learned", "sumo"}
    for driver in ("learned", "sumo"):
        (row,) = rows[driver]
        assert row["value"] == 0.5 and row["ended"] > 5, (driver, row)
    # SUMO's drivers, measured by microtraffic's metrics: they do not crash
    assert rows["sumo"][0]["crashed"] == 0
