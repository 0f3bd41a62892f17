"""SUMO's own measurements of a run: tripinfo, collisions and the SSM device (TTC, PET).

These come from SUMO's output files (``SumoEnv(outputs=folder)``), not from the env: trip
duration, time loss (against driving at the desired speed) and waiting time per vehicle, every
collision SUMO detected, and the surrogate safety measures of its SSM device: per conflict
(two vehicles closer than the device's thresholds) the minimum time to collision and the
post-encroachment time. Vehicles are split by class: ``learned`` (vType ``mt_learner``, under
external control) and ``sumo`` (every SUMO driver). Waiting off the map for a free slot
(microtraffic's admission rule) happens before SUMO knows a vehicle, so it is in no SUMO time.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from microtraffic_sumo.vtypes import LEARNER_TYPE

__all__ = ["CLASSES", "TTC_CRITICAL", "PET_CRITICAL", "read_tripinfo", "read_collisions",
           "read_ssm", "summarise"]

CLASSES = ("learned", "sumo")
TTC_CRITICAL = 1.5  # s: a conflict whose minimum TTC is below this counts as critical
PET_CRITICAL = 1.0  # s


def _class(vtype: str | None) -> str:
    return "learned" if vtype == LEARNER_TYPE else "sumo"


def _parse(path: Path) -> ET.Element | None:
    """The root of a SUMO output file; None for a file SUMO has not finished (it completes
    them when the simulation is closed or reloaded)."""
    try:
        return ET.parse(path).getroot()
    except (ET.ParseError, FileNotFoundError):
        return None


def _float(el: ET.Element, key: str) -> float:
    try:
        return float(el.get(key, "nan"))
    except ValueError:
        return math.nan


def read_tripinfo(paths: Iterable[Path]) -> list[dict[str, Any]]:
    """One row per vehicle: ``class``, ``arrived`` (reached its destination), ``duration``,
    ``time_loss``, ``waiting_time``, ``depart_delay`` (s) and ``vaporized`` (SUMO's reason
    for removing it early: a collision, a timeout of the env, or the end of the run)."""
    rows = []
    for path in paths:
        root = _parse(path)
        if root is None:
            continue
        for trip in root.iter("tripinfo"):
            vaporized = trip.get("vaporized") or ""
            rows.append({
                "id": trip.get("id"), "class": _class(trip.get("vType")),
                "arrived": not vaporized and _float(trip, "arrival") >= 0,
                "duration": _float(trip, "duration"), "time_loss": _float(trip, "timeLoss"),
                "waiting_time": _float(trip, "waitingTime"),
                "depart_delay": _float(trip, "departDelay"), "vaporized": vaporized,
            })
    return rows


def read_collisions(paths: Iterable[Path]) -> list[dict[str, Any]]:
    """One row per collision: ``type`` (SUMO's: ``collision`` on a lane, ``junction``, ...),
    ``lane``, ``collider`` and ``victim`` classes, their speeds."""
    rows = []
    for path in paths:
        root = _parse(path)
        if root is None:
            continue
        for c in root.iter("collision"):
            rows.append({"time": _float(c, "time"), "type": c.get("type"), "lane": c.get("lane"),
                         "collider": _class(c.get("colliderType")),
                         "victim": _class(c.get("victimType")),
                         "collider_speed": _float(c, "colliderSpeed"),
                         "victim_speed": _float(c, "victimSpeed")})
    return rows


def read_ssm(paths: Iterable[Path]) -> list[dict[str, Any]]:
    """One row per conflict SUMO's SSM device logged: ``ego``, ``foe`` ids, ``min_ttc`` and
    ``pet`` (s; NaN where SUMO measured none)."""
    rows = []
    for path in paths:
        root = _parse(path)
        if root is None:
            continue
        for c in root.iter("conflict"):
            ttc, pet = c.find("minTTC"), c.find("PET")
            rows.append({"ego": c.get("ego"), "foe": c.get("foe"),
                         "min_ttc": _float(ttc, "value") if ttc is not None else math.nan,
                         "pet": _float(pet, "value") if pet is not None else math.nan})
    return rows


def _mean(values: list[float]) -> float:
    finite = [v for v in values if math.isfinite(v)]
    return sum(finite) / len(finite) if finite else math.nan


def summarise(files: Mapping[str, Iterable[Path]]) -> dict[str, Any]:
    """SUMO's metrics of a run from ``{"tripinfo": [...], "collisions": [...], "ssm": [...]}``
    (``SumoEnv.output_files()``), per vehicle class, as plain JSON-ready data."""
    trips = read_tripinfo(files.get("tripinfo", []))
    collisions = read_collisions(files.get("collisions", []))
    conflicts = read_ssm(files.get("ssm", []))
    cls = {t["id"]: t["class"] for t in trips}
    out: dict[str, Any] = {}
    for name in CLASSES:
        mine = [t for t in trips if t["class"] == name]
        done = [t for t in mine if t["arrived"]]
        out[name] = {
            "vehicles": len(mine), "arrived": len(done),
            "mean_duration": _mean([t["duration"] for t in done]),
            "mean_time_loss": _mean([t["time_loss"] for t in done]),
            "mean_waiting_time": _mean([t["waiting_time"] for t in done]),
            "mean_depart_delay": _mean([t["depart_delay"] for t in mine]),
            "collisions": sum(1 for c in collisions if name in (c["collider"], c["victim"])),
        }
        with_class = [c for c in conflicts
                      if name in (cls.get(c["ego"] or ""), cls.get(c["foe"] or ""))]
        ttc = [c["min_ttc"] for c in with_class if math.isfinite(c["min_ttc"])]
        pet = [c["pet"] for c in with_class if math.isfinite(c["pet"])]
        out[name]["ssm"] = {
            "conflicts": len(with_class),
            "min_ttc": min(ttc) if ttc else math.nan, "mean_min_ttc": _mean(ttc),
            f"ttc_below_{TTC_CRITICAL:g}s": sum(1 for x in ttc if x < TTC_CRITICAL),
            "min_pet": min(pet) if pet else math.nan, "mean_pet": _mean(pet),
            f"pet_below_{PET_CRITICAL:g}s": sum(1 for x in pet if x < PET_CRITICAL),
        }
    kinds: dict[str, int] = {}
    for c in collisions:
        key = f"{c['collider']}>{c['victim']} {c['type']}"
        kinds[key] = kinds.get(key, 0) + 1
    out["collisions"] = {"total": len(collisions), "by_kind": kinds}
    return out
