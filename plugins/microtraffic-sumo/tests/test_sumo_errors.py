"""Bad input gives a clear error, never a crash of this process nor a process left behind."""

from __future__ import annotations

import os

import psutil
import pytest
from microtraffic_sumo import SumoError, make_sumo
from microtraffic_sumo.env import _libsumo
from microtraffic_sumo.netfile import read_net
from microtraffic_sumo.netgen import build_net, roundabout_net

LANE = '<lane id="e_0" index="0" speed="13.9" length="50" shape="0,0 50,0"/>'


def _no_sumo_children() -> bool:
    return not [p for p in psutil.Process(os.getpid()).children(recursive=True)
                if "sumo" in p.name() or "netconvert" in p.name()]


def test_missing_net_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="no SUMO network file at .*nowhere.net.xml"):
        make_sumo(net_file=tmp_path / "nowhere.net.xml")
    with pytest.raises(ValueError, match="needs net_file"):
        make_sumo()


@pytest.mark.parametrize("text, message", [
    ('<net><edge id="e" from="a" to="b">' + LANE, "malformed XML"),  # truncated
    ("<routes/>", r"root element is <routes>, expected <net>"),
    ("<net><foo/></net>", "no edge that cars may use"),  # SUMO 1.28 itself crashes on this
    ('<net><edge id="e" from="a" to="b"><lane id="e_0" index="0" speed="x" length="5" '
     'shape="0,0 5,0"/></edge></net>', "non-numeric length or speed"),
    ('<net><edge id="e" from="a" to="b"><lane id="e_0" index="0" speed="9" length="5" '
     'shape="0,0"/></edge></net>', "fewer than 2 points"),
])
def test_malformed_net_files_are_refused_before_sumo_reads_them(tmp_path, text, message):
    path = tmp_path / "bad.net.xml"
    path.write_text(text)
    with pytest.raises(ValueError, match=message):
        read_net(path)
    with pytest.raises(ValueError, match=message):
        make_sumo(net_file=path)
    assert _no_sumo_children()


def test_a_net_sumo_rejects_is_a_sumo_error_with_sumos_message(tmp_path):
    """Well-formed for us, wrong for SUMO (junctions missing): SUMO's own words, from a child
    process (SUMO may crash on such files; this process must not)."""
    path = tmp_path / "nojunctions.net.xml"
    path.write_text(f'<net version="1.20"><edge id="e" from="a" to="b">{LANE}</edge></net>')
    with pytest.raises(SumoError) as err:
        make_sumo(net_file=path, typologies={"car": 1})
    assert "sumo" in str(err.value) and str(path) in str(err.value)
    assert _no_sumo_children()


def test_bad_route_files(tmp_path):
    net = roundabout_net()
    broken = tmp_path / "broken.rou.xml"
    broken.write_text('<routes><vehicle id="a" depart="0"')
    with pytest.raises(ValueError, match="broken.rou.xml.* malformed XML"):
        make_sumo(net_file=net, route_files=broken)
    unknown = tmp_path / "unknown.rou.xml"
    unknown.write_text('<routes><vehicle id="a" depart="0"><route edges="in0 nowhere"/>'
                       "</vehicle></routes>")
    with pytest.raises(SumoError, match="nowhere"):
        make_sumo(net_file=net, route_files=unknown)
    with pytest.raises(FileNotFoundError, match="no SUMO input file"):
        make_sumo(net_file=net, route_files=tmp_path / "missing.rou.xml")
    with pytest.raises(ValueError, match="demand is SUMO's own"):
        make_sumo(net_file=net, route_files=unknown, density=0.2)
    assert _no_sumo_children()


def test_netconvert_errors_are_reported():
    nodes = '<nodes><node id="a" x="0" y="0"/></nodes>'
    edges = '<edges><edge id="e" from="a" to="b"/></edges>'  # node b does not exist
    with pytest.raises(SumoError, match="netconvert exited with status 1") as err:
        build_net(nodes, edges, name="broken")
    assert "b" in str(err.value)
    assert _no_sumo_children()


@pytest.mark.parametrize("kwargs, message", [
    ({"num_envs": 4}, "one SUMO simulation per process"),
    ({"obs_mode": "raster"}, "features only"),
    ({"sumo_step": 0.3}, "must divide dt"),
    ({"typologies": {"car": 8, "truck": 2}}, "one learning typology"),
    ({"drivers": "idm"}, "unknown drivers"),
    ({"background": -1}, "background must be an integer"),
    ({"sumo_options": ["--no-such-option", "1"]}, "no-such-option"),
])
def test_bad_options(kwargs, message, roundabout):
    with pytest.raises((ValueError, SumoError), match=message):
        roundabout(**kwargs)


def test_one_simulation_per_process(roundabout):
    first, second = roundabout(typologies={"car": 2}), roundabout(typologies={"car": 2})
    first.reset()
    with pytest.raises(SumoError, match="another SumoEnv runs it"):
        second.reset()
    first.close()
    td = second.reset()  # free again once the first is closed
    assert td["car", "mask"].shape == (1, 2)


def test_sumo_errors_while_running_name_the_call(roundabout):
    env = roundabout(typologies={"car": 2})
    env.reset()
    ls = _libsumo()
    with pytest.raises(SumoError, match=r"add\('x', 'no_such_route'\) at t=0.1 s: Invalid route"):
        env._sumo(ls.vehicle.add, "x", "no_such_route")
    env.close()
    with pytest.raises(SumoError, match="reset the env first"):
        env._step(env.full_action_spec.zero())
