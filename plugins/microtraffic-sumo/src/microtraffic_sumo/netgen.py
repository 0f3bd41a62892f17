"""The SUMO twin of microtraffic's roundabout: plain node/edge XML, built by netconvert.

The lane centrelines are those of :func:`microtraffic.sim.layouts.roundabout_network` (ring
radius, arm length, 30-degree entries, separate merge and diverge points on the ring), written
as SUMO edges with ``spreadType="center"`` so that each single-lane edge's lane runs on the
very centreline. Every merge and diverge point is a priority node, the ring has the higher
edge priority and is declared a ``<roundabout>``, so netconvert gives the entries the minor
links (SUMO drivers give way there). netconvert then cuts the edges back around each node and
joins them with internal (junction) lanes: the one change to the geometry, a smooth curve
some 8 m long through each junction instead of the original polyline.

Networks are cached by the hash of their XML (and the SUMO version) under
``$MICROTRAFFIC_SUMO_CACHE`` (default ``~/.cache/microtraffic-sumo``): netconvert runs once
per layout, and concurrent workers never see a half-written file.
"""

from __future__ import annotations

import hashlib
import math
import os
import tempfile
from pathlib import Path
from xml.sax.saxutils import quoteattr

from microtraffic.sim.layouts import roundabout_network
from microtraffic_sumo.tools import run_tool, sumo_version

__all__ = ["cache_dir", "roundabout_xml", "write_roundabout_xml", "build_net", "roundabout_net"]

RING_PRIORITY, ARM_PRIORITY = 2, 1
EDGE_SPEED = 14.0  # m/s: the car's top speed; SUMO drivers' desired speed comes from speedFactor
NETCONVERT_OPTIONS = (
    "--offset.disable-normalization", "true",  # keep microtraffic's coordinates
    "--no-turnarounds", "true",
    # no curvature speed limits on the junction lanes: microtraffic has none either, and
    # SUMO drivers slowing down inside every junction are leaders no microtraffic car met
    "--junctions.limit-turn-speed", "-1",
    "--output.street-names", "false",
)


def cache_dir() -> Path:
    """Where generated networks are kept (``$MICROTRAFFIC_SUMO_CACHE`` or the user cache)."""
    env = os.environ.get("MICROTRAFFIC_SUMO_CACHE")
    base = Path(env) if env else Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")
                                      ) / "microtraffic-sumo"
    base.mkdir(parents=True, exist_ok=True)
    return base


def _shape(points) -> str:
    return " ".join(f"{float(x):.3f},{float(y):.3f}" for x, y in points.tolist())


def roundabout_xml(arms: int = 3, radius: float = 15.0, arm_length: float = 40.0,
                   lane_width: float = 3.5, speed: float = EDGE_SPEED) -> tuple[str, str]:
    """``(nodes, edges)`` plain XML of the roundabout (edge ids: ``in{k}``, ``out{k}``,
    ``ring{i}``, as microtraffic's lanes; counter-clockwise, right-hand traffic)."""
    net = roundabout_network(arms, radius, arm_length, lane_width)
    nodes: dict[str, tuple[float, float]] = {}
    ends: dict[str, tuple[str, str]] = {}

    def node(name: str, p) -> str:
        nodes[name] = (float(p[0]), float(p[1]))
        return name

    for k in range(arms):
        lane_in, lane_out = net.lanes[f"in{k}"], net.lanes[f"out{k}"]
        ends[f"in{k}"] = (node(f"a{k}in", lane_in.points[0]), node(f"m{k}", lane_in.points[-1]))
        ends[f"out{k}"] = (node(f"d{k}", lane_out.points[0]), node(f"a{k}out",
                                                                     lane_out.points[-1]))

    def nearest(p) -> str:
        return min((n for n in nodes if n[0] in "md"),
                   key=lambda n: math.dist(nodes[n], (float(p[0]), float(p[1]))))

    ring = sorted((n for n in net.lanes if n.startswith("ring")), key=lambda n: int(n[4:]))
    for name in ring:
        pts = net.lanes[name].points
        ends[name] = (nearest(pts[0]), nearest(pts[-1]))
    node_xml = ["<nodes>"]
    for name, (x, y) in nodes.items():
        kind = "priority" if name[0] in "md" else "dead_end"
        node_xml.append(f'    <node id="{name}" x="{x:.3f}" y="{y:.3f}" type="{kind}"/>')
    node_xml.append("</nodes>\n")
    edge_xml = ["<edges>"]
    for name, lane in net.lanes.items():
        frm, to = ends[name]
        prio = RING_PRIORITY if name.startswith("ring") else ARM_PRIORITY
        edge_xml.append(
            f'    <edge id="{name}" from="{frm}" to="{to}" priority="{prio}" numLanes="1" '
            f'speed="{speed:.2f}" width="{lane_width:.2f}" spreadType="center" '
            f"shape={quoteattr(_shape(lane.points))}/>")
    ring_nodes = " ".join(ends[name][0] for name in ring)
    edge_xml.append(f'    <roundabout nodes="{ring_nodes}" edges="{" ".join(ring)}"/>')
    edge_xml.append("</edges>\n")
    return "\n".join(node_xml), "\n".join(edge_xml)


def write_roundabout_xml(folder: str | Path, **layout: float) -> tuple[Path, Path]:
    """Write ``roundabout.nod.xml`` and ``roundabout.edg.xml`` into ``folder``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    nodes, edges = roundabout_xml(**layout)  # type: ignore[arg-type]
    nod, edg = folder / "roundabout.nod.xml", folder / "roundabout.edg.xml"
    nod.write_text(nodes)
    edg.write_text(edges)
    return nod, edg


def build_net(nodes: str, edges: str, name: str = "net") -> Path:
    """A ``.net.xml`` built by netconvert from plain node and edge XML, cached by content."""
    key = hashlib.sha256(
        "\0".join([nodes, edges, sumo_version(), *NETCONVERT_OPTIONS]).encode()).hexdigest()[:16]
    folder = cache_dir()
    target = folder / f"{name}-{key}.net.xml"
    if target.is_file():
        return target
    with tempfile.TemporaryDirectory(dir=folder, prefix=".build-") as tmp:
        (Path(tmp) / "in.nod.xml").write_text(nodes)
        (Path(tmp) / "in.edg.xml").write_text(edges)
        # relative names only: the net file records its inputs, and must not name this machine
        run_tool("netconvert", ["-n", "in.nod.xml", "-e", "in.edg.xml", "-o", "out.net.xml",
                                *NETCONVERT_OPTIONS], cwd=tmp, what=f"building {name}")
        os.replace(Path(tmp) / "out.net.xml", target)
    return target


def roundabout_net(arms: int = 3, radius: float = 15.0, arm_length: float = 40.0,
                   lane_width: float = 3.5) -> Path:
    """The cached ``.net.xml`` of the roundabout (built on first use)."""
    nodes, edges = roundabout_xml(arms, radius, arm_length, lane_width)
    return build_net(nodes, edges, name=f"roundabout{arms}")
