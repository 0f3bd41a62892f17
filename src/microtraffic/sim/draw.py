"""Top-view RGB pictures of a world, for people (the policies see :mod:`~.raster`'s layers).

Pure torch / numpy rasterisation, no display or GUI toolkit: the lanes and give-way lines of a
layout are stamped once per picture size and kept on the network itself
(``Network.extras``), so the cache lives and dies with the layout; vehicles are splatted as
filled rotated rectangles in the colours the caller gives, with a light front bumper.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from microtraffic.sim.geometry import resample, stamp
from microtraffic.sim.network import Network
from microtraffic.sim.world import World

__all__ = ["ROAD", "GRASS", "LINE", "BUMPER", "background", "top_view"]

ROAD = (70, 70, 70)
GRASS = (30, 95, 45)
LINE = (235, 235, 235)
BUMPER = (250, 250, 250)
MARGIN = 5.0  # m of grass around the layout
LINE_HALF_WIDTH = 0.2  # m, at least: give-way lines stay visible in small pictures


def background(net: Network, size: int) -> tuple[np.ndarray, tuple[float, float], float]:
    """The layout's picture ``[size, size, 3]`` uint8, its lower-left corner (m) and its
    resolution (m per pixel); cached on ``net`` per size."""
    key = ("top_view", size)
    if key in net.extras:
        return net.extras[key]
    pts = torch.cat([lane.points.float() for lane in net.lanes])
    lo = pts.min(0).values - MARGIN
    hi = pts.max(0).values + MARGIN
    res = float((hi - lo).max()) / size
    road = torch.zeros(size, size, dtype=torch.uint8)
    for lane in net.lanes:
        stamp(road, resample(lane.points.double(), res / 2).float(), net.lane_width / 2, lo, res)
    stop = torch.zeros(size, size, dtype=torch.uint8)
    cpu = net.points.cpu()
    for r, s_line in net.yield_lines():
        k = min(int(round(s_line / net.ds)), cpu.shape[1] - 2)
        p, d = cpu[r, k], cpu[r, k + 1] - cpu[r, k]
        d = d / torch.linalg.norm(d).clamp_min(1e-6)
        normal = torch.stack([-d[1], d[0]])
        t = torch.linspace(-net.lane_width / 2, net.lane_width / 2, 24)[:, None]
        stamp(stop, p + t * normal, max(res * 0.6, LINE_HALF_WIDTH), lo, res)
    img = np.empty((size, size, 3), np.uint8)
    img[:] = GRASS
    img[road.numpy() > 0] = ROAD
    img[stop.numpy() > 0] = LINE
    out = (img[::-1].copy(), (float(lo[0]), float(lo[1])), res)  # row 0 at the top: y up
    net.extras[key] = out
    return out


def top_view(world: World, env_index: int, size: int, colours: np.ndarray) -> np.ndarray:
    """RGB ``[size, size, 3]`` uint8 of world ``env_index``, vehicle slot ``i`` drawn in
    ``colours[i]`` (``[N, 3]`` uint8)."""
    if not 0 <= env_index < world.E:
        raise IndexError(f"env_index must be in [0, {world.E}), got {env_index}")
    net = world.net
    if net.parts is not None:  # a union: draw this environment's own layout
        net = net.parts[int(world.layout_of_env[env_index])]
    bg, (x0, y0), res = background(net, size)
    img = bg.copy()
    active = world.active[env_index].cpu().numpy()
    if not active.any():
        return img
    xy, heading = world.pose()
    xy, heading = xy[env_index].cpu().numpy(), heading[env_index].cpu().numpy()
    length, width = world.length.cpu().numpy(), world.width.cpu().numpy()
    # splat points covering each footprint, half a pixel apart
    step = res * 0.5
    for_len = max(2, math.ceil(float(length.max()) / step) + 1)
    for_wid = max(2, math.ceil(float(width.max()) / step) + 1)
    gu, gv = np.meshgrid(np.linspace(-0.5, 0.5, for_len), np.linspace(-0.5, 0.5, for_wid),
                         indexing="ij")
    gu, gv = gu.reshape(1, -1), gv.reshape(1, -1)
    idx = np.nonzero(active)[0]
    a = gu * length[idx, None]
    b = gv * width[idx, None]
    c, s = np.cos(heading[idx])[:, None], np.sin(heading[idx])[:, None]
    px = xy[idx, 0, None] + a * c - b * s
    py = xy[idx, 1, None] + a * s + b * c
    col = ((px - x0) / res).astype(int)
    row = size - 1 - ((py - y0) / res).astype(int)
    ok = (col >= 0) & (col < size) & (row >= 0) & (row < size)
    colour = np.broadcast_to(colours[idx][:, None, :], (len(idx), gu.shape[1], 3))
    img[row[ok], col[ok]] = colour[ok]
    front = np.abs(gu - 0.5) < 0.5 / for_len * 2  # the front bumper shows the heading
    fmask = ok & np.broadcast_to(front, ok.shape)
    img[row[fmask], col[fmask]] = BUMPER
    return img
