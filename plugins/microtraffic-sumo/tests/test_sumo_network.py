"""The SUMO twin of the roundabout: built by netconvert from plain XML, read back into
microtraffic's road model with the built-in's routes, priorities and features."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import torch
from microtraffic_sumo import netgen
from microtraffic_sumo.env import no_uturn
from microtraffic_sumo.netfile import compile_net, read_net
from microtraffic_sumo.state import SumoState

from microtraffic.sim import layouts
from microtraffic.sim.features import features


def _arms(edges) -> tuple[int, int]:
    return int(edges[0][-1]), int(edges[-1][-1])


def test_net_is_built_from_plain_xml_and_cached(tmp_path, monkeypatch):
    monkeypatch.setenv("MICROTRAFFIC_SUMO_CACHE", str(tmp_path))
    nodes, edges = netgen.roundabout_xml()
    root = ET.fromstring(edges)
    assert {e.get("spreadType") for e in root.iter("edge")} == {"center"}
    assert len(root.findall("edge")) == 12  # 3 entries, 3 exits, 6 ring segments
    path = netgen.roundabout_net()
    assert path.parent == tmp_path and path.suffixes[-2:] == [".net", ".xml"]
    net = ET.parse(path).getroot()
    ring = net.find("roundabout")
    assert ring is not None and len(ring.get("edges", "").split()) == 6
    assert str(tmp_path) not in path.read_text()  # the file names no folder of this machine
    # the entries' links are minor (SUMO drivers give way), the ring's major
    states = {c.get("from"): c.get("state") for c in net.iter("connection") if c.get("via")}
    assert {states[f"in{k}"] for k in range(3)} == {"m"}
    assert {s for f, s in states.items() if f.startswith("ring")} == {"M"}
    mtime = path.stat().st_mtime_ns
    assert netgen.roundabout_net() == path and path.stat().st_mtime_ns == mtime  # cached


def test_twin_has_the_builtin_routes_and_right_of_way():
    twin = compile_net(read_net(netgen.roundabout_net()), route_filter=no_uturn)
    net, ref = twin.network, layouts.roundabout()
    ref_routes = {(int(r[0][-1]), int(r[-1][-1])): i for i, r in enumerate(ref.route_lanes)}
    assert net.num_routes == ref.num_routes == 6
    ref_pos, ref_yield = ref.route_conflicts()
    pos, yields = net.route_conflicts()
    for r, edges in enumerate(twin.edges):
        i = ref_routes[_arms(edges)]
        assert math.isclose(float(net.length[r]), float(ref.length[i]), rel_tol=0.01)
        # each route gives way exactly once, at its entry's merge, as in the built-in
        assert int(yields[r].sum()) == int(ref_yield[i].sum()) == 1
        first = float(pos[r][yields[r]][0])
        assert abs(first - float(ref_pos[i][ref_yield[i]][0])) < 2.5  # m: the merge point
    # the entry stop lines lie where the built-in's do (within a metre)
    yl = net.c_valid & net.c_yield
    ref_yl = ref.c_valid & ref.c_yield
    for r, edges in enumerate(twin.edges):
        i = ref_routes[_arms(edges)]
        assert abs(float(net.c_in[r][yl[r]].min()) - float(ref.c_in[i][ref_yl[i]].min())) < 1.0


def test_features_in_sumo_match_the_builtin_at_the_same_positions(roundabout):
    """Vehicles driven in SUMO, then placed at the same world positions on the built-in
    roundabout: microtraffic's features agree column by column within 3 m / 50 (the twin's
    merge points lie about 2 m further along, where SUMO's junction lanes join)."""
    from microtraffic_sumo.env import _libsumo

    env = roundabout(typologies={"car": 6}, seed=3, density=0.25)
    ls = _libsumo()
    td = env.reset()
    for _ in range(40):
        td["car", "action"] = torch.tensor([[1, 2, 1, 2, 1, 0]])
        td = env.step_and_maybe_reset(td)[1]
    obs = td["car", "observation"][0]
    ref = layouts.roundabout()
    state = SumoState(ref, 6, env.config.max_vehicle_steps, (4.5, 1.8))
    routes = {(int(r[0][-1]), int(r[-1][-1])): i for i, r in enumerate(ref.route_lanes)}
    a, mine = state.np, env.state.np
    placed = 0
    for slot in range(6):
        vid = env._slot_vid[slot]
        if vid is None or not mine["active"][0, slot]:
            continue
        r = routes[_arms(env._edges[slot])]
        x, y = ls.vehicle.getPosition(vid)  # SUMO's front bumper, in microtraffic's frame
        n = int(float(ref.length[r]) / ref.ds) + 1
        d = (ref.points[r, :n] - torch.tensor([x, y])).square().sum(-1)
        k = int(d.argmin())
        assert math.sqrt(float(d[k])) < 0.6  # the twin's lanes lie on the built-in's
        a["route"][0, slot], a["s"][0, slot] = r, k * ref.ds
        a["route_end"][0, slot] = float(ref.length[r])
        for key in ("v", "accel", "age", "active", "target_speed"):
            a[key][0, slot] = mine[key][0, slot]
        placed += 1
    assert placed >= 4
    state.interaction = state.relate()
    expected = features(state.as_world(), 4)[0]
    present = mine["active"][0]
    torch.testing.assert_close(obs[present], expected[present], atol=0.061, rtol=0.0)


def test_no_uturn_filter():
    assert no_uturn(["in0", "ring0", "out1"])
    assert not no_uturn(["in1", "ring2", "ring3", "ring4", "ring5", "ring0", "ring1", "out1"])
