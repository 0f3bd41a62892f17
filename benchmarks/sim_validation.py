"""Traffic theory as the check of the simulator, with its baseline drivers (IDM + gap acceptance).

Prints tables and writes plots (PNG) to ``--out`` (default ``runs/sim_validation``):

1. **Baseline figures**: crash and timeout ratios (minor road apart) of the IDM baseline
   (``IDMPolicy``, discrete actions, as learners are compared with) on every built-in layout and
   the heavy-vehicles plugin's T-junction, for several car/truck mixes, at the default demand.
2. **Ring road fundamental diagram**: flow against density on a ring built with the
   ``RoadNetwork`` builder, beside IDM's equilibrium ``s*(v) = (s0 + v T) / sqrt(1 - (v/v0)^d)``
   for the same parameters and vehicle length.
3. **Roundabout entry capacity** against the circulating flow in front of the entry, beside
   HCM 2010's single-lane curve ``c = 1130 exp(-0.001 v_c)`` (veh/h) and Siegloch's formula with
   the drivers' own gaps.
4. **Minor-road capacity at the intersection** against the conflicting major flow, beside the
   gap-acceptance formulas of Harders and Siegloch with the drivers' critical gap and follow-up
   time.
5. **Time-step robustness**: the baseline figures at ``dt`` 0.1, 0.2 and 0.4 s.
6. **The T-junction's stem** (heavy-vehicles plugin): its capacity per car/truck mix with the
   stem saturated, and HCM 2010's mean control delay at the stem's design demand.

Capacity runs use the continuous IDM (the background drivers), many slots (so that the slot
pool never binds), long arms and a 3 m/s entry speed (so that arrivals can feed a queue faster
than the entry discharges it: with 40 m arms and the default 5 m/s, an entry's arrivals top out
at about 750 veh/h), a saturated entry (``demand=inf``) and Poisson streams elsewhere.

Usage: ``python benchmarks/sim_validation.py [--quick] [--out DIR] [--only NAME ...]``
(``NAME`` in ``baseline ring roundabout intersection dt stem``).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import torch

from microtraffic.agents.idm import IDMParams, idm_accel
from microtraffic.eval.capacity import hcm_capacity, priority_points
from microtraffic.sim import (
    RoadNetwork,
    VehicleParams,
    World,
    arc,
    intersection_network,
    roundabout_network,
)

SECONDS_PER_HOUR = 3600.0
CAPACITY_DT = 0.4  # s
CAPACITY_SPAWN_SPEED = 3.0  # m/s: arrivals that keep a long queue fed (see the docstring)
CAPACITY_ARM = 100.0  # m
RING_RADIUS = 80.0  # m: a gentle curve (503 m around)
CAR = VehicleParams()
LIFE = 60.0  # s: a vehicle's time limit in the baseline and dt tables


def _table(title: str, header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    cells = [[str(h) for h in header]] + [[_fmt(x) for x in r] for r in rows]
    width = [max(len(r[i]) for r in cells) for i in range(len(header))]
    line = "  ".join("-" * w for w in width)
    out = [title, line, "  ".join(c.rjust(w) for c, w in zip(cells[0], width)), line]
    out += ["  ".join(c.rjust(w) for c, w in zip(r, width)) for r in cells[1:]]
    out.append(line)
    return "\n".join(out)


def _fmt(x: object) -> str:
    if isinstance(x, float):
        return "-" if math.isnan(x) else f"{x:,.2f}" if abs(x) < 100 else f"{x:,.0f}"
    return str(x)


def _plot(out: Path, name: str, draw: Callable) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4.2))
    draw(ax)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / f"{name}.png", dpi=120)
    plt.close(fig)


# ---------------------------------------------------------------------------- 1. baseline
def _baseline_run(name: str, mix: dict[str, int], dt: float, seconds: float, envs: int,
                  seed: int) -> dict[str, float]:
    """Crash and timeout ratios, throughput and mean speed of ``IDMPolicy`` in one env."""
    from microtraffic.agents import IDMPolicy
    from microtraffic.envs import make

    env = make(name, num_envs=envs, typologies=mix, seed=seed, dt=dt,
               max_vehicle_steps=round(LIFE / dt))
    policy, w, net = IDMPolicy(env), env.world, env.world.net
    priority = {lane.name: lane.priority for lane in net.lanes}
    lowest = min(priority[n] for n in net.entry_lanes)
    minor = torch.tensor([priority[r[0]] == lowest for r in net.route_lanes])
    totals = dict(ended=0, crashed=0, timed_out=0, arrived=0, minor=0, minor_out=0)
    speed_sum, speed_n = 0.0, 0
    td = env.reset()
    with torch.no_grad():
        for _ in range(round(seconds / dt)):
            td = policy(td)
            out, td = env.step_and_maybe_reset(td)
            for g in env.groups:
                nxt, sl = out["next", g], env.group_slices[g]
                done = nxt["done"][..., 0]
                on_minor = minor[w.route[:, sl]]
                timed_out = nxt["info", "timed_out"][..., 0]
                totals["ended"] += int(done.sum())
                totals["crashed"] += int(nxt["info", "crashed"].sum())
                totals["timed_out"] += int(timed_out.sum())
                totals["arrived"] += int(nxt["info", "arrived"].sum())
                totals["minor"] += int((done & on_minor).sum())
                totals["minor_out"] += int((timed_out & on_minor).sum())
                mask = td[g, "mask"]
                speed_sum += float(nxt["info", "speed"][..., 0][mask].sum())
                speed_n += int(mask.sum())
    ended = max(1, totals["ended"])
    return {
        "ended": totals["ended"],
        "crash %": 100.0 * totals["crashed"] / ended,
        "timeout %": 100.0 * totals["timed_out"] / ended,
        "minor-road timeout %": 100.0 * totals["minor_out"] / max(1, totals["minor"]),
        "throughput veh/h": totals["arrived"] * SECONDS_PER_HOUR / (envs * seconds),
        "mean speed m/s": speed_sum / max(1, speed_n),
    }


def _layouts() -> list[tuple[str, str]]:
    from microtraffic import plugins

    names = [("roundabout", "roundabout"), ("intersection", "intersection")]
    if "t_junction" in plugins.names(plugins.ENVS):
        names.append(("t_junction", "t_junction"))
    return names


def _mixes() -> list[dict[str, int]]:
    from microtraffic import plugins

    mixes = [{"car": 8}]
    if "truck" in plugins.names(plugins.AGENT_TYPES):
        mixes += [{"car": 6, "truck": 2}, {"car": 4, "truck": 4}, {"truck": 6}]
    return mixes


def baseline(out: Path, quick: bool) -> str:
    seconds, envs = (240.0, 16) if quick else (600.0, 32)
    rows = []
    for label, name in _layouts():
        for mix in _mixes():
            r = _baseline_run(name, mix, 0.4, seconds, envs, seed=0)
            rows.append([label, "+".join(f"{n} {g}" for g, n in mix.items()), r["ended"],
                         r["crash %"], r["timeout %"], r["minor-road timeout %"],
                         r["throughput veh/h"]])
    return _table(f"Baseline drivers (IDMPolicy), default demand, dt 0.4 s, {envs} worlds x "
                  f"{seconds:.0f} s, {LIFE:.0f} s time limit",
                  ["layout", "mix", "ended", "crash %", "timeout %", "minor-road timeout %",
                   "throughput veh/h"], rows)


# ---------------------------------------------------------------------------- 2. ring road
def ring_network(radius: float = RING_RADIUS) -> RoadNetwork:
    """A ring road as the builder makes it: two laps of the same circle (lanes ``a*`` then
    ``b*``), so that a vehicle can be wrapped back by one lap without moving in space."""
    net = RoadNetwork()
    quarter = math.pi / 2
    for lap in ("a", "b"):
        for k in range(4):
            net.add_lane(f"{lap}{k}", arc((0.0, 0.0), radius, k * quarter, (k + 1) * quarter,
                                          step=0.5))
    names = [f"{lap}{k}" for lap in ("a", "b") for k in range(4)]
    for src, dst in zip(names, names[1:]):
        net.connect(src, dst)
    return net


def idm_equilibrium_flow(density: float, p: IDMParams, v0: float, length: float) -> float:
    """Flow (veh/h) of IDM's homogeneous equilibrium at ``density`` (veh/km): the speed ``v``
    whose equilibrium gap ``(s0 + v T) / sqrt(1 - (v / v0)^delta)`` equals the spacing less
    the vehicle length (bisection)."""
    gap = 1000.0 / density - length
    if gap <= p.min_gap:
        return 0.0
    lo, hi = 0.0, v0 * (1 - 1e-9)
    for _ in range(100):
        v = 0.5 * (lo + hi)
        s_eq = (p.min_gap + v * p.time_headway) / math.sqrt(1 - (v / v0) ** p.exponent)
        lo, hi = (v, hi) if s_eq < gap else (lo, v)
    return density * 0.5 * (lo + hi) * 3.6


def ring(out: Path, quick: bool) -> str:
    """Vehicles evenly spread on the ring (a small random offset), continuous IDM, the leader of
    the front vehicle taken one lap ahead; flow = density x space-mean speed after settling."""
    p, v0 = IDMParams(), CAR.cruise_speed
    densities = [10, 20, 30, 40, 50, 60, 80, 100, 120, 140] if not quick else [10, 30, 50, 80,
                                                                                 120]
    net = ring_network().compile()
    lap = float(net.length[0]) / 2
    E, N = len(densities), max(round(d * lap / 1000) for d in densities)
    dt, settle, measure = 0.2, (300.0 if not quick else 150.0), (300.0 if not quick else 100.0)
    w = World(net, [CAR] * N, E, dt=dt, demand=0.0, max_vehicle_steps=10**9,
              generator=torch.Generator().manual_seed(0))
    w.reset(torch.zeros(E, dtype=torch.bool))
    counts = torch.tensor([round(d * lap / 1000) for d in densities])
    gen = torch.Generator().manual_seed(1)
    active = torch.arange(N)[None, :] < counts[:, None]
    spacing = lap / counts.clamp_min(1).float()
    s0 = CAR.length + 1.0 + torch.arange(N)[None, :] * spacing[:, None]
    s0 = s0 + (torch.rand(E, N, generator=gen) - 0.5) * 0.2
    w.active, w.route = active, torch.zeros(E, N, dtype=torch.long)
    w.s = torch.where(active, s0, 0.0)
    w.v = torch.where(active, torch.full((E, N), 0.5 * v0), 0.0)
    w.interaction = w._interact()
    start = CAR.length + 1.0
    speed_sum, n = torch.zeros(E), 0
    crashes = 0
    for step in range(round((settle + measure) / dt)):
        it = w.interaction
        # the front vehicle follows the rear one, a lap ahead
        s = torch.where(w.active, w.s, torch.inf)
        rear = s.argmin(1)
        s_front = torch.where(w.active, w.s, -torch.inf)
        front = s_front.argmax(1)
        e = torch.arange(E)
        gap = it.leader_gap.clone()
        lead_v = it.leader_speed.clone()
        ring_gap = w.s[e, rear] + lap - CAR.length - w.s[e, front]
        gap[e, front] = torch.where(counts > 1, ring_gap, torch.inf)
        lead_v[e, front] = w.v[e, rear]
        w.interaction = dataclasses.replace(it, leader_gap=gap, leader_speed=lead_v)
        res = w.step(idm_accel(w.interaction, w.v, w.target_speed, w.length, p))
        crashes += int(res.crashed.sum())
        # wrap: a vehicle a lap past the start goes back one lap (the same place)
        w.s = torch.where(w.active & (w.s >= start + lap), w.s - lap, w.s)
        w.interaction = w._interact()
        if step * dt >= settle:
            speed_sum += torch.where(w.active, w.v, 0.0).sum(1) / counts.clamp_min(1)
            n += 1
    speed = speed_sum / n
    rows, measured = [], []
    for k in range(len(densities)):
        real_d = float(counts[k]) / lap * 1000
        q = real_d * float(speed[k]) * 3.6
        q_eq = idm_equilibrium_flow(real_d, p, v0, CAR.length)
        rows.append([f"{real_d:.1f}", float(speed[k]), q, q_eq,
                     100.0 * (q - q_eq) / q_eq if q_eq > 0 else math.nan])
        measured.append((real_d, q))
    grid = [d for d in range(2, 175)]
    curve = [(d, idm_equilibrium_flow(d, p, v0, CAR.length)) for d in grid]

    def draw(ax) -> None:
        ax.plot([x for x, _ in curve], [y for _, y in curve], "k-",
                label="IDM equilibrium (analytic)")
        ax.plot([x for x, _ in measured], [y for _, y in measured], "o", label="simulated ring")
        ax.set_xlabel("density (veh/km)")
        ax.set_ylabel("flow (veh/h)")
        ax.set_title(f"Ring road, {lap:.0f} m, IDM v0={v0:g} m/s T={p.time_headway:g} s "
                     f"s0={p.min_gap:g} m, L={CAR.length:g} m", fontsize=9)

    _plot(out, "ring_fundamental_diagram", draw)
    worst = max(abs(r[4]) for r in rows if not math.isnan(r[4]))
    return _table(f"Ring road fundamental diagram ({lap:.0f} m ring, {crashes} crashes); "
                  f"largest deviation {worst:.1f} %",
                  ["density veh/km", "speed m/s", "flow veh/h", "IDM equilibrium veh/h",
                   "deviation %"], rows)


# ---------------------------------------------------------------------------- capacity runs
def _capacity_run(net, demand: Sequence[float], seconds: float, warmup: float, envs: int,
                  slots: int, entry: int, seed: int, ref: dict[int, float]) -> dict:
    """Throughput of entry ``entry`` (veh/h, its vehicles crossing their first give-way line)
    with continuous IDM drivers, the flows of every entry, and the passages of the priority
    vehicles at their conflict points ``ref`` (route -> arc position): flow, mean speed and
    headways (s)."""
    w = World(net, [CAR] * slots, envs, dt=CAPACITY_DT, demand=tuple(demand),
              spawn_speed=CAPACITY_SPAWN_SPEED, max_vehicle_steps=10**9,
              generator=torch.Generator().manual_seed(seed))
    w.reset()
    p = IDMParams()
    lines = torch.full((net.num_routes,), math.inf)
    for r, s_line in net.yield_lines():
        lines[r] = s_line
    point = torch.full((net.num_routes,), math.inf)
    for r, pos in ref.items():
        point[r] = pos
    crossed, speeds = 0, []
    times: list[list[float]] = [[] for _ in range(envs)]
    ended = torch.zeros(len(net.entry_lanes))
    crashes, saturated, n = 0, 0.0, 0
    steps, first = round((warmup + seconds) / CAPACITY_DT), round(warmup / CAPACITY_DT)
    for step in range(steps):
        s_prev = w.s
        res = w.step(idm_accel(w.interaction, w.v, w.target_speed, w.length, p))
        if step < first:
            continue
        line = lines[w.route]
        from_entry = net.entry[w.route] == entry
        crossed += int((res.acted & from_entry & (s_prev <= line) & (w.s > line)).sum())
        pt = point[w.route]
        passing = res.acted & (s_prev < pt) & (w.s >= pt)
        for e, i in passing.nonzero().tolist():
            times[e].append(step * CAPACITY_DT)
            speeds.append(float(w.v[e, i]))
        for k in range(len(net.entry_lanes)):
            ended[k] += float((res.arrived & (net.entry[w.route] == k)).sum())
        crashes += int(res.crashed.sum())
        saturated += float((w.waiting[:, entry] > 0).float().mean())
        n += 1
    hours = envs * seconds / SECONDS_PER_HOUR
    headways = [b - a for ts in times for a, b in zip(ts, ts[1:])]
    return {"capacity": crossed / hours, "flows": (ended / hours).tolist(),
            "priority flow": sum(len(ts) for ts in times) / hours,
            "priority speed": sum(speeds) / max(1, len(speeds)), "headways": headways,
            "hours": hours, "crashes": crashes, "saturated": saturated / max(1, n)}


def _siegloch(q: float, t_c: float, t_f: float) -> float:
    """Siegloch (1973): ``c = 3600 / t_f exp(-q (t_c - t_f / 2) / 3600)`` (veh/h)."""
    return SECONDS_PER_HOUR / t_f * math.exp(-q * (t_c - t_f / 2) / SECONDS_PER_HOUR)


def _harders(q: float, t_c: float, t_f: float) -> float:
    """Harders (1968): ``c = q exp(-q t_c) / (1 - exp(-q t_f))`` (veh/h, q in veh/h)."""
    qs = q / SECONDS_PER_HOUR
    if qs <= 0:
        return SECONDS_PER_HOUR / t_f
    return SECONDS_PER_HOUR * qs * math.exp(-qs * t_c) / (1 - math.exp(-qs * t_f))


def _gap_capacity(headways: Sequence[float], hours: float, t_c: float, t_f: float) -> float:
    """Capacity (veh/h) that the same gap acceptance gets from the headways the priority stream
    actually had: a gap ``g >= t_c`` lets ``floor((g - t_c) / t_f) + 1`` vehicles go (the
    premise of Harders' formula, without its exponential headways)."""
    return sum(math.floor((g - t_c) / t_f) + 1 for g in headways if g >= t_c) / hours


def _critical_gap(net, route: int, other: int, p: IDMParams, other_speed: float) -> float:
    """The gap (s, between passages of priority vehicles at the conflict) that the baseline
    driver standing at its line needs: ``max(t_critical, time to clear + 0.5 s)`` before the
    priority vehicle reaches its zone, plus the time that vehicle spends in the zone."""
    from microtraffic.sim.network import vehicle_conflicts

    t = vehicle_conflicts(net, [(CAR.length, CAR.width)])
    need = 0.0
    for k in t.valid[0, 0, route, other].nonzero()[:, 0].tolist():
        if not bool(t.yields[0, 0, route, other, k]):
            continue
        stop = float(t.c_in[0, 0, route, other, k]) - p.stop_gap
        d_clear = max(float(t.point[0, 0, route, other, k]) + CAR.length + 2.0,
                      float(t.exit[0, 0, route, other, k])) - stop
        t_clear = math.sqrt(2 * d_clear / p.accel)
        zone = float(t.exit[0, 0, other, route, k]) - float(t.c_in[0, 0, other, route, k])
        need = max(need, max(p.t_critical, t_clear + 0.5) + zone / other_speed)
    return need


def _capacity_table(title: str, first_col: str, levels, runs, t_c: float, t_f: float,
                    reference: Callable[[float], float] | None, ref_name: str) -> tuple:
    rows, points = [], []
    for q, r in zip(levels, runs):
        qp, c = r["priority flow"], r["capacity"]
        h, sg = _harders(qp, t_c, t_f), _siegloch(qp, t_c, t_f)
        gap = _gap_capacity(r["headways"], r["hours"], t_c, t_f) if qp > 0 else c
        row = [q, qp, c, r["saturated"], r["crashes"], h, 100 * (c - h) / h, sg,
               100 * (c - sg) / sg, gap, 100 * (c - gap) / gap]
        if reference is not None:
            ref = reference(qp)
            row += [ref, 100 * (c - ref) / ref]
        rows.append(row)
        points.append((qp, c))
    header = [first_col, "priority flow veh/h", "capacity veh/h", "saturated", "crashes",
              "Harders veh/h", "vs Harders %", "Siegloch veh/h", "vs Siegloch %",
              "own gaps veh/h", "vs own gaps %"]
    if reference is not None:
        header += [f"{ref_name} veh/h", f"vs {ref_name} %"]
    return _table(title, header, rows), points


# ---------------------------------------------------------------------------- 3. roundabout
def roundabout_capacity(out: Path, quick: bool) -> str:
    """Entry 0 saturated; the other entries' demand makes the circulating flow in front of it
    (the ring vehicles passing its merge point)."""
    net = roundabout_network(arms=4, radius=15.0, arm_length=CAPACITY_ARM).compile(
        route_filter=lambda lanes: lanes[0].arm != lanes[-1].arm)
    entry = 0
    ours = next(r for r in range(net.num_routes) if int(net.entry[r]) == entry)
    ref = priority_points(net, ours)
    levels = [0, 150, 300, 450, 600, 800] if not quick else [0, 250, 500]
    seconds, warmup, envs = (900.0, 120.0, 8) if not quick else (300.0, 90.0, 6)
    runs = [_capacity_run(net, [math.inf] + [float(q)] * (len(net.entry_lanes) - 1), seconds,
                          warmup, envs, 40, entry, seed=3, ref=ref) for q in levels]
    p = IDMParams()
    t_f = SECONDS_PER_HOUR / max(runs[0]["capacity"], 1.0)
    speed = [r["priority speed"] for r in runs[1:]]
    t_c = _critical_gap(net, ours, next(iter(ref)), p, sum(speed) / len(speed))

    table, points = _capacity_table(
        f"Roundabout entry capacity (4 arms, r 15 m, {CAPACITY_ARM:.0f} m arms, entry 0 "
        f"saturated) against the circulating flow; drivers' effective t_c {t_c:.1f} s "
        f"(critical gap or clearing time + 0.5 s, plus a ring vehicle's time in the zone), "
        f"t_f {t_f:.2f} s (saturation flow); 'own gaps': the gap acceptance applied to the "
        f"ring's measured headways", "demand/other arm", levels, runs, t_c, t_f, hcm_capacity,
        "HCM")

    def draw(ax) -> None:
        xs = list(range(0, 1300, 20))
        ax.plot(xs, [hcm_capacity(x) for x in xs], "k-", label="HCM 2010: 1130 exp(-0.001 v_c)")
        ax.plot(xs, [_siegloch(x, t_c, t_f) for x in xs], "k--",
                label=f"Siegloch, drivers' t_c={t_c:.1f} s, t_f={t_f:.1f} s")
        ax.plot(xs, [_harders(x, t_c, t_f) for x in xs], "k:", label="Harders, same gaps")
        ax.plot([x for x, _ in points], [y for _, y in points], "o", label="simulated entry")
        ax.set_xlabel("circulating flow v_c (veh/h)")
        ax.set_ylabel("entry capacity (veh/h)")
        ax.set_title("Single-lane roundabout (r 15 m), baseline drivers", fontsize=9)

    _plot(out, "roundabout_entry_capacity", draw)
    return table


# ---------------------------------------------------------------------------- 4. intersection
def minor_capacity(out: Path, quick: bool) -> str:
    """The minor arm 1 saturated, with one movement at a time: the right turn merges into the
    major stream from the east (arm 0), the straight crosses both major streams."""
    levels = [0, 150, 300, 500, 700, 900] if not quick else [0, 300, 600]
    seconds, warmup, envs = (900.0, 120.0, 8) if not quick else (300.0, 90.0, 6)
    p = IDMParams()
    tables, curves = [], {}
    for movement, keep in (("right", {"c1r", "c0s"}), ("straight", {"c1s", "c0s", "c2s"})):
        net = intersection_network(arm_length=CAPACITY_ARM).compile(
            route_filter=lambda lanes, keep=keep: lanes[1].name in keep)
        entries = net.entry_lanes
        minor = next(r for r, ln in enumerate(net.route_lanes) if ln[0] == "in1")
        ref = priority_points(net, minor)
        runs = []
        for q in levels:  # the major demand q split over the major streams
            per = q / len(ref)
            demand = [math.inf if e == "in1" else per for e in entries]
            runs.append(_capacity_run(net, demand, seconds, warmup, envs, 40,
                                      entries.index("in1"), seed=5, ref=ref))
        t_f = SECONDS_PER_HOUR / max(runs[0]["capacity"], 1.0)
        speed = [r["priority speed"] for r in runs[1:]]
        t_c = max(_critical_gap(net, minor, m, p, sum(speed) / len(speed)) for m in ref)
        table, points = _capacity_table(
            f"Minor-road capacity, intersection, minor {movement} ({CAPACITY_ARM:.0f} m arms, "
            f"arm 1 saturated) against the conflicting major flow; drivers' effective t_c "
            f"{t_c:.1f} s, t_f {t_f:.2f} s (nominal t_critical {p.t_critical:g} s, t_followup "
            f"{p.t_followup:g} s: Harders {_harders(600, p.t_critical, p.t_followup):.0f} veh/h "
            f"at 600 veh/h)", "major demand veh/h", levels, runs, t_c, t_f, None, "")
        tables.append(table)
        curves[movement] = (points, t_c, t_f)

    def draw(ax) -> None:
        xs = list(range(0, 1100, 20))
        for (movement, (points, t_c, t_f)), colour in zip(curves.items(), ("C0", "C1")):
            ax.plot(xs, [_harders(x, t_c, t_f) for x in xs], "-", color=colour,
                    label=f"Harders, {movement}: t_c={t_c:.1f} s, t_f={t_f:.1f} s")
            ax.plot(xs, [_siegloch(x, t_c, t_f) for x in xs], ":", color=colour,
                    label=f"Siegloch, {movement}")
            ax.plot([x for x, _ in points], [y for _, y in points], "o", color=colour,
                    label=f"simulated, minor {movement}")
        ax.set_xlabel("conflicting major flow (veh/h)")
        ax.set_ylabel("minor-road capacity (veh/h)")
        ax.set_title("Unsignalised intersection, baseline drivers", fontsize=9)

    _plot(out, "minor_road_capacity", draw)
    return "\n\n".join(tables)


# ---------------------------------------------------------------------------- 5. time step
DT_TOLERANCE = {"crash %": 0.1, "timeout %": 1.0, "throughput veh/h": 0.10,
                "mean speed m/s": 0.3}
"""Agreement asked of the baseline figures across dt 0.1, 0.2 and 0.4 s: crash and timeout
ratios within these percentage points, throughput within this fraction of its mean, mean speed
within these m/s."""


def dt_robustness(out: Path, quick: bool) -> str:
    seconds, envs = (240.0, 16) if quick else (480.0, 32)
    rows, verdict = [], []
    cases = [("roundabout", {"car": 8}), ("intersection", {"car": 8})]
    if len(_layouts()) > 2:
        cases += [("roundabout", {"car": 6, "truck": 2}), ("t_junction", {"car": 6, "truck": 2})]
    for name, mix in cases:
        figs = {dt: _baseline_run(name, mix, dt, seconds, envs, seed=0) for dt in (0.1, 0.2, 0.4)}
        for dt, r in figs.items():
            rows.append([name, "+".join(f"{n} {g}" for g, n in mix.items()), dt, r["crash %"],
                         r["timeout %"], r["throughput veh/h"], r["mean speed m/s"]])
        ok = []
        for key, tol in DT_TOLERANCE.items():
            vals = [r[key] for r in figs.values()]
            spread = max(vals) - min(vals)
            if key == "throughput veh/h":
                spread /= max(1e-9, sum(vals) / len(vals))
            ok.append(spread <= tol)
        verdict.append(f"{name} {mix}: {'within' if all(ok) else 'OUTSIDE'} the tolerance")
    tol = ", ".join(f"{k} {v:g}" + (" (fraction)" if k.startswith("throughput") else "")
                    for k, v in DT_TOLERANCE.items())
    return _table(f"Time-step robustness, baseline drivers, {envs} worlds x {seconds:.0f} s "
                  f"(tolerance: spread of {tol})",
                  ["layout", "mix", "dt s", "crash %", "timeout %", "throughput veh/h",
                   "mean speed m/s"], rows) + "\n" + "\n".join(verdict)


# ------------------------------------------------------------- 6. the T-junction's stem
HCM_PERIOD = 0.25  # h: HCM 2010's analysis period T in the control-delay formula


def hcm_control_delay(capacity: float, demand: float, period: float = HCM_PERIOD) -> float:
    """HCM 2010's mean control delay (s/veh) of a two-way-stop-controlled approach:
    ``3600/c + 900 T [(x - 1) + sqrt((x - 1)^2 + (3600/c) x / (450 T))] + 5``, ``x = v/c``."""
    x = demand / capacity
    return (SECONDS_PER_HOUR / capacity + 900 * period
            * ((x - 1) + math.sqrt((x - 1) ** 2 + SECONDS_PER_HOUR / capacity * x
                                   / (450 * period))) + 5)


def stem_capacity(out: Path, quick: bool) -> str:
    """The heavy-vehicles plugin's T-junction: its stem saturated, the major arms at their
    design demand, per car/truck mix; the stem's capacity, the design demand's degree of
    saturation and HCM 2010's mean control delay there. A mean delay near half the time limit
    means that a share of the stem's vehicles time out without any starvation."""
    from microtraffic import plugins

    if "t_junction" not in plugins.names(plugins.ENVS):
        return "T-junction stem: skipped (the heavy-vehicles plugin is not installed)"
    from microtraffic_heavy_vehicles.layout import MAJOR_DEMAND, STEM_DEMAND

    from microtraffic.agents import IDMPolicy
    from microtraffic.envs import make

    seconds, warmup, envs, dt = (600.0, 60.0, 32, 0.4) if not quick else (300.0, 60.0, 16, 0.4)
    rows = []
    for mix in _mixes():
        slots = {g: n * 3 // 2 for g, n in mix.items()}  # enough slots to keep the queue fed
        env = make("t_junction", num_envs=envs, typologies=slots, seed=0, dt=dt,
                   max_vehicle_steps=10**9, demand=(MAJOR_DEMAND, math.inf, MAJOR_DEMAND))
        policy, w = IDMPolicy(env), env.world
        stem = torch.tensor([r[0] == "in1" for r in w.net.route_lanes])
        arrived = crashed = 0
        td = env.reset()
        with torch.no_grad():
            for step in range(round((warmup + seconds) / dt)):
                td = policy(td)
                nxt, td = env.step_and_maybe_reset(td)
                if step < round(warmup / dt):
                    continue
                for g in env.groups:
                    on_stem = stem[w.route[:, env.group_slices[g]]]
                    arrived += int((nxt["next", g, "info", "arrived"][..., 0] & on_stem).sum())
                    crashed += int(nxt["next", g, "info", "crashed"].sum())
        capacity = arrived * SECONDS_PER_HOUR / (envs * seconds)
        delay = hcm_control_delay(capacity, STEM_DEMAND) if capacity > STEM_DEMAND else math.inf
        rows.append(["+".join(f"{n} {g}" for g, n in mix.items()), capacity,
                     STEM_DEMAND / max(capacity, 1e-9), delay, crashed])
    return _table(f"T-junction stem saturated, major arms at {MAJOR_DEMAND:.0f} veh/h each, "
                  f"{envs} worlds x {seconds:.0f} s: capacity, and at the stem's design demand "
                  f"({STEM_DEMAND:.0f} veh/h) the degree of saturation and HCM 2010's mean "
                  f"control delay (T = {HCM_PERIOD} h)",
                  ["mix (as in the baseline table)", "stem capacity veh/h", "x at design demand",
                   "HCM control delay s", "crashes"], rows)


SECTIONS = {"baseline": baseline, "ring": ring, "roundabout": roundabout_capacity,
            "intersection": minor_capacity, "dt": dt_robustness, "stem": stem_capacity}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer points, shorter runs")
    parser.add_argument("--out", default="runs/sim_validation", help="folder for the plots")
    parser.add_argument("--only", nargs="*", choices=list(SECTIONS), help="sections to run")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for name in args.only or list(SECTIONS):
        t0 = time.perf_counter()
        print(SECTIONS[name](out, args.quick))
        print(f"({name}: {time.perf_counter() - t0:.0f} s)\n", flush=True)
    print(f"plots in {out}")


if __name__ == "__main__":
    main()
