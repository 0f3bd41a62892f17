"""Style sweeps outside the trained range, non-finite sweep values, and the report's strict
JSON and full-width summary table (built from hand-made metrics: no training)."""

from __future__ import annotations

import json
import math
import warnings

import pytest
import torch
from tensordict.nn import TensorDictModuleBase

from microtraffic.eval.metrics import TrafficMetrics
from microtraffic.eval.report import TABLE, summary_table, write_report
from microtraffic.eval.sweep import (
    StyleExtrapolationWarning,
    check_sweep_values,
    parse_sweep,
    style_sweep,
    trained_ranges,
)

SPEC = {"name": "roundabout", "kwargs": {"typologies": {"car": 2}},
        "transforms": [["style", {"ranges": {"aggressiveness": [0.2, 0.8]}}]]}


def _metrics(ended: int, speed: float) -> TrafficMetrics:
    return TrafficMetrics(ended=ended, arrived=ended, crashed=0, timed_out=0, vehicle_steps=10,
                          mean_speed=speed, mean_travel_time=math.nan, mean_entry_gap=math.inf,
                          throughput_per_min=1.0)


class _Idle(TensorDictModuleBase):
    """A stand-in learned policy: always the first action."""

    in_keys = [("car", "observation")]
    out_keys = [("car", "action")]

    def forward(self, td):
        td.set(("car", "action"), torch.zeros(td.get(("car", "mask")).shape, dtype=torch.long))
        return td


@pytest.mark.parametrize("text", ["aggressiveness=0,nan", "aggressiveness=inf",
                                  "target_speed=5,-inf,6"])
def test_parse_sweep_refuses_non_finite_values(text):
    with pytest.raises(ValueError, match=r"is not a finite number; expected finite values"):
        parse_sweep(text)
    assert parse_sweep("aggressiveness=0,0.5,1") == ("aggressiveness", [0.0, 0.5, 1.0])


def test_trained_ranges_are_the_defaults_overridden_by_the_recipe():
    assert trained_ranges(SPEC) == {"aggressiveness": (0.2, 0.8), "target_speed": (4.5, 8.5)}
    pinned = {**SPEC, "transforms": [["style", {"fixed": {"target_speed": 6.0}}]]}
    assert trained_ranges(pinned) == {"aggressiveness": (0.0, 1.0)}
    assert trained_ranges({**SPEC, "transforms": []}) == {}


def test_check_sweep_values_names_each_extrapolated_value():
    messages = check_sweep_values(SPEC, "aggressiveness", [0.0, 0.2, 0.5, 0.8, 1.5])
    assert messages == [
        "sweep aggressiveness=0 is outside the trained range [0.2, 0.8]: its metrics are an "
        "extrapolation",
        "sweep aggressiveness=1.5 is outside the trained range [0.2, 0.8]: its metrics are an "
        "extrapolation",
    ]
    assert check_sweep_values(SPEC, "target_speed", [4.5, 8.5]) == []
    assert "target_speed=9 " in check_sweep_values(SPEC, "target_speed", [9.0])[0]
    for bad in (math.nan, math.inf, "fast"):
        with pytest.raises(ValueError, match=r"sweep aggressiveness=.*expected a finite number"):
            check_sweep_values(SPEC, "aggressiveness", [0.5, bad])
    with pytest.raises(ValueError, match="not 'patience'"):
        check_sweep_values(SPEC, "patience", [0.5])


def test_style_sweep_warns_outside_the_trained_range_and_refuses_nan_before_running():
    with pytest.raises(ValueError, match="expected a finite number"):
        style_sweep(SPEC, None, "aggressiveness", [0.5, math.nan], idm=True)
    with pytest.warns(StyleExtrapolationWarning, match=r"aggressiveness=1 is outside the "
                                                       r"trained range \[0.2, 0.8\]"):
        out = style_sweep(SPEC, [_Idle()], "aggressiveness", [0.5, 1.0], steps=3, num_envs=1)
    assert [v for v, _ in out] == [0.5, 1.0]
    with warnings.catch_warnings():
        warnings.simplefilter("error", StyleExtrapolationWarning)  # the untrained IDM: silent
        style_sweep(SPEC, None, "aggressiveness", [1.0], steps=3, num_envs=1, idm=True)


def _results():
    sweep = [(0.0, {"car": _metrics(4, 5.0)}), (0.5, {"car": _metrics(0, math.nan)}),
             (1.5, {"car": _metrics(2, 7.0)})]
    return {"aggressiveness": {"learned": sweep, "idm": sweep}}


def test_metrics_json_is_strict_and_labels_extrapolation(tmp_path):
    ranges = {"aggressiveness": (0.0, 1.0), "target_speed": (4.5, 8.5)}
    out = write_report(tmp_path, _results(), group="car",
                       meta={"note": math.nan, "counters": {"frames": 10, "rate": math.inf}},
                       trained_ranges=ranges)
    text = (out / "metrics.json").read_text()
    assert "NaN" not in text and "Infinity" not in text
    data = json.loads(text, parse_constant=lambda c: pytest.fail(f"non-strict JSON: {c}"))
    rows = data["sweeps"]["aggressiveness"]["learned"]
    assert [r["extrapolated"] for r in rows] == [False, False, True]
    assert rows[1]["positive_ratio"] is None and rows[1]["mean_speed"] is None
    assert rows[0]["mean_entry_gap"] is None and rows[0]["positive_ratio"] == 1.0
    assert data["meta"] == {"note": None, "counters": {"frames": 10, "rate": None}}
    assert data["trained_ranges"] == {"aggressiveness": [0.0, 1.0]}
    assert "* outside the trained range" in (out / "summary.txt").read_text()
    assert (out / "sweep_aggressiveness.png").stat().st_size > 1000
    assert rows[0]["pet_below_1_5s"] is None and rows[0]["pet_histogram"] == []  # no world
    assert (out / "safety.png").stat().st_size > 1000
    plain = json.loads((write_report(tmp_path / "plain", _results(), group="car")
                        / "metrics.json").read_text())
    assert "extrapolated" not in plain["sweeps"]["aggressiveness"]["idm"][0]


def test_summary_table_prints_full_column_names_and_stars_extrapolation():
    table = summary_table(_results(), "car", {"aggressiveness": (0.0, 1.0)})
    head, rule, *rows, note = table.splitlines()
    assert head.split() == ["style", "value", "driver", *TABLE]
    assert len(rule) == len(head) and all(len(r) == len(head) for r in rows)
    starred = [r for r in rows if "*" in r]
    assert len(starred) == 2 and all(" 1.50* " in r for r in starred)  # learned and idm
    assert note == "* outside the trained range (extrapolation): aggressiveness [0, 1]"
    row = rows[2].split()  # 0.5, learned: nothing ended, nothing measured
    assert row[:3] == ["aggressiveness", "0.50", "learned"] and row[3] == "-"
    assert "*" not in summary_table(_results(), "car")
