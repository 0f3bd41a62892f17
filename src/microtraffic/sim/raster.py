"""Egocentric semantic rasters, batched: static layers gathered, obstacles scattered.

Layers (channels) of a ``size x size`` image covering ``extent x extent`` metres, the vehicle at
the centre heading up (row 0 is ahead, column 0 is to the left):

0. navigable space (any lane),
1. own path (the lanes of the own route),
2. give-way lines of the own route,
3. ... obstacles: the footprints of the other vehicles now, then in each of the previous
   ``frames - 1`` steps, all drawn in the current ego frame (so motion shows as a trail).

The static layers depend only on the route and the arc position, so they are precomputed every
``step`` metres along every route (one uint8 per pixel) and gathered. Obstacles are drawn by
testing, for each other vehicle, only the few dozen pixels around its centre and scattering the
hits; no Python loop over vehicles or environments.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from microtraffic.sim.geometry import stamp
from microtraffic.sim.network import Network
from microtraffic.sim.world import World

STOP_LINE_HALF_WIDTH = 0.4  # m: give-way lines in the raster's layer 2


def _dense(points: Tensor, step: float) -> Tensor:
    from microtraffic.sim.geometry import resample

    return resample(points.double(), step).float()


class Rasterizer:
    """Renders the egocentric layers of every slot of a :class:`World` (see module docstring)."""

    def __init__(
        self, world: World, size: int = 84, extent: float = 50.0, frames: int = 4,
        step: float = 1.0,
    ) -> None:
        if size < 8:
            raise ValueError(f"raster size must be >= 8 pixels, got {size!r}")
        if not extent > 0:
            raise ValueError(f"raster extent must be > 0 (metres), got {extent!r}")
        if frames < 1:
            raise ValueError(f"raster frames must be >= 1, got {frames!r}")
        use_huge_pages()  # for the processes started after this one (A3C's workers)
        self.world = world
        self.size, self.extent, self.frames, self.step = int(size), float(extent), int(frames), step
        self.res = self.extent / self.size
        self.dtype = torch.uint8  # 0/1 layers: a quarter of float32's memory and traffic
        self.shape = (3 + self.frames, self.size, self.size)
        # rows [R * Q + 1, 3, H * W] uint8 0/1: route r at arc position q is row r * Q + q, and
        # the last row is blank (empty slots). A union's layouts each on their own (they share
        # the plane), written straight into the one table: built per layout and concatenated,
        # the table was held three times over at its build's peak (3.6 GB for 16 drawn layouts)
        nets = world.net.parts or [world.net]
        self.Q = max(self._positions(n) for n in nets)
        routes = sum(n.num_routes for n in nets)
        static = torch.zeros(routes * self.Q + 1, 3, self.size * self.size, dtype=torch.uint8)
        table = static[:-1].view(routes, self.Q, 3, -1)
        first = 0
        for n in nets:
            self._precompute(n, table[first:first + n.num_routes])
            first += n.num_routes
        self.static = static.to(world.device)
        E, N = world.E, world.N
        self.history = torch.zeros(self.frames, E, N, 3, device=world.device)
        self.history_alive = torch.zeros(self.frames, E, N, dtype=torch.bool, device=world.device)
        # how far beyond the image a vehicle centre may lie and still show
        half_diag = float(torch.sqrt((world.length / 2) ** 2 + (world.width / 2) ** 2).max())
        # splat points covering each footprint, spaced below res / sqrt(2) so no inner pixel
        # is missed; scaled per slot to its own length and width
        spacing = self.res * 0.7
        nu = max(2, math.ceil(float(world.length.max()) / spacing) + 1)
        nv = max(2, math.ceil(float(world.width.max()) / spacing) + 1)
        gu = torch.linspace(-0.5, 0.5, nu, device=world.device)
        gv = torch.linspace(-0.5, 0.5, nv, device=world.device)
        uu, vv = torch.meshgrid(gu, gv, indexing="ij")
        self._along = uu.reshape(1, -1) * world.length[:, None] * 0.999  # [N, P]
        self._across = vv.reshape(1, -1) * world.width[:, None] * 0.999
        self._half_diag = half_diag

    # ------------------------------------------------------------------ static layers
    def _positions(self, net: Network) -> int:
        """Arc positions precomputed per route: every ``step`` metres of the longest route."""
        return int(math.ceil(float(net.length.max()) / self.step)) + 1

    def _precompute(self, net: Network, out: Tensor) -> None:
        """Write ``net``'s static layers into ``out`` (``[R, Q, 3, H * W]``, ``Q`` at least its
        own positions; the positions past a route's own repeat its last)."""
        cpu_pts = net.points.cpu()
        R = net.num_routes
        wres = self.res / 2
        lanes = [lane.points.float() for lane in net.lanes]
        allpts = torch.cat(lanes)
        margin = self.extent
        lo = allpts.min(0).values - margin
        hi = allpts.max(0).values + margin
        Wg = int(math.ceil(float(hi[0] - lo[0]) / wres)) + 1
        Hg = int(math.ceil(float(hi[1] - lo[1]) / wres)) + 1
        half = net.lane_width / 2
        nav = torch.zeros(Hg, Wg, dtype=torch.uint8)
        for lane in lanes:
            stamp(nav, _dense(lane, wres), half, lo, wres)
        path = torch.zeros(R, Hg, Wg, dtype=torch.uint8)
        stop = torch.zeros(R, Hg, Wg, dtype=torch.uint8)
        lengths = net.length.cpu()
        for r in range(R):
            n = int(lengths[r] / net.ds) + 1
            stamp(path[r], _dense(cpu_pts[r, :n], wres), half, lo, wres)
        for r, s_line in net.yield_lines():
            k = min(int(round(s_line / net.ds)), cpu_pts.shape[1] - 2)
            p = cpu_pts[r, k]
            d = cpu_pts[r, k + 1] - p
            d = d / torch.linalg.norm(d).clamp_min(1e-6)
            normal = torch.stack([-d[1], d[0]])
            t = torch.linspace(-half, half, 16)[:, None]
            stamp(stop[r], p + t * normal, STOP_LINE_HALF_WIDTH, lo, wres)
        # ego poses every `step` metres (vehicle centre) along each route
        Q = self._positions(net)
        q = torch.arange(Q, dtype=torch.float32) * self.step
        idx = (q / net.ds).round().long().clamp(0, cpu_pts.shape[1] - 1)
        centre = cpu_pts[:, idx]  # [R, Q, 2]
        heading = net.heading.cpu()[:, idx]  # [R, Q]
        # pixel centres in the ego frame: x right, y forward
        c = (torch.arange(self.size, dtype=torch.float32) + 0.5 - self.size / 2) * self.res
        fwd = -c  # row 0 is ahead
        gy, gx = torch.meshgrid(fwd, c, indexing="ij")
        for r in range(R):
            cos, sin = heading[r].cos()[:, None, None], heading[r].sin()[:, None, None]
            # forward = (cos, sin), right = (sin, -cos)
            wx = centre[r, :, 0, None, None] + gy * cos + gx * sin
            wy = centre[r, :, 1, None, None] + gy * sin - gx * cos
            gxn = (wx - lo[0]) / (wres * (Wg - 1)) * 2 - 1
            gyn = (wy - lo[1]) / (wres * (Hg - 1)) * 2 - 1
            grid = torch.stack([gxn, gyn], -1)
            # one route's world layers at a time: all routes' in float32 at once were the
            # build's peak (tens of MB, whatever the number of envs)
            layers = torch.stack([nav, path[r], stop[r]]).float()[None].expand(Q, -1, -1, -1)
            crop = F.grid_sample(layers, grid, mode="nearest", align_corners=True)
            out[r, :Q] = (crop > 0.5).reshape(Q, 3, -1)
        out[:, Q:] = out[:, Q - 1 : Q]

    # ------------------------------------------------------------------ per step
    def _current(self) -> tuple[Tensor, Tensor]:
        xy, heading = self.world.pose()
        return torch.cat([xy, heading[..., None]], -1), self.world.active

    def reset(self, envs: Tensor | None = None) -> None:
        """Start the obstacle history of the given environments (all by default) afresh: a new
        world has no past, so every frame shows the present."""
        cur, alive = self._current()
        if envs is None:
            self.history[:] = cur
            self.history_alive[:] = alive
        else:
            self.history[:, envs] = cur[envs]
            self.history_alive[:, envs] = alive[envs]

    def _push(self) -> None:
        cur, alive = self._current()
        self.history = torch.cat([cur[None], self.history[:-1]], 0)
        self.history_alive = torch.cat([alive[None], self.history_alive[:-1]], 0)

    def render(self, slots: slice | None = None, advance: bool = True) -> Tensor:
        """Layers ``[E, n, C, H, W]`` for the slots ``slots`` (default all) in the current state;
        ``advance`` records the current poses as the newest obstacle frame first."""
        if advance:
            self._push()
        w = self.world
        sl = slots if slots is not None else slice(0, w.N)
        E, N = w.E, w.N
        H = W = self.size
        HW = H * W
        C = 3 + self.frames
        route = w.route[:, sl]
        n = route.shape[1]
        length = w.length[sl]
        out = torch.empty(E, n, C, HW, dtype=self.dtype, device=w.device)
        # static layers: gather at the nearest precomputed arc position, unpack the bits
        sc = ((w.s[:, sl] - length / 2) / self.step).round().long().clamp(0, self.Q - 1)
        active = w.active[:, sl]
        row_idx = torch.where(active, route * self.Q + sc, self.static.shape[0] - 1)  # last: 0
        # straight into the output: a gathered copy first cost a fresh buffer (page faults) and
        # a second pass, 8x the gather itself at 1024 roundabouts
        torch.index_select(self.static, 0, row_idx.view(-1),
                           out=out.view(E * n, C, HW)[:, :3])
        # obstacles: splat points covering every other footprint, all frames, in the ego frame
        obst = out[:, :, 3:]
        obst.zero_()
        xy_now = self.history[0, :, sl, :2]
        th_now = self.history[0, :, sl, 2]
        others = self.history  # [F, E, N, 3]
        dx = others[:, :, None, :, 0] - xy_now[None, :, :, None, 0]  # [F, E, n, N]
        dy = others[:, :, None, :, 1] - xy_now[None, :, :, None, 1]
        c, s = th_now.cos()[None, :, :, None], th_now.sin()[None, :, :, None]
        fwd = dx * c + dy * s
        right = dx * s - dy * c
        rel = others[:, :, None, :, 2] - th_now[None, :, :, None]
        reach = self.extent / 2 + self._half_diag
        near = (right.abs() < reach) & (fwd.abs() < reach)  # [F, E, n, N]
        self_mask = torch.zeros(n, N, dtype=torch.bool, device=w.device)
        self_mask[torch.arange(n), torch.arange(N)[sl]] = True
        keep = self.history_alive[:, :, None, :] & ~self_mask & near & active[None, :, :, None]
        # only the (frame, ego, other) triples that can show up are splatted
        f_i, e_i, i_i, j_i = keep.nonzero(as_tuple=True)
        rr, ff, rl = right[keep][:, None], fwd[keep][:, None], rel[keep]
        sr, cr = rl.sin()[:, None], rl.cos()[:, None]
        a = self._along[j_i]  # [M, P] metres along the other vehicle
        q = self._across[j_i]
        x = rr - a * sr + q * cr
        y = ff + a * cr + q * sr
        col = (x * (1.0 / self.res) + W / 2).floor().long()
        row = (H / 2 - y * (1.0 / self.res)).floor().long()
        hit = (col >= 0) & (col < W) & (row >= 0) & (row < H)
        base = ((e_i * n + i_i) * C + 3 + f_i) * HW
        flat = base[:, None] + row * W + col
        out.view(-1)[flat[hit]] = 1
        return out.view(E, n, C, H, W)


def use_huge_pages() -> bool:
    """Turn on PyTorch's transparent huge pages for CPU allocations of 2 MB and more
    (c10's ``THP_MEM_ALLOC_ENABLE``) unless the variable is already set; True if it is on.

    Every raster step hands out a fresh observation tensor, and beyond glibc's 32 MB mmap
    threshold each one page-faults in 4 kB at a time: at 256 roundabouts that was most of a
    step (docs/simulator.md, "Memory and allocation"). :class:`Rasterizer` calls it, so every
    raster env does. PyTorch reads the variable once, at the process's first CPU allocation
    (importing torchrl makes one), so it takes in the processes started afterwards, which
    inherit it: A3C's workers, since the trainer builds an env before it starts them. The
    calling process keeps what it had: start it with ``THP_MEM_ALLOC_ENABLE=1`` for raster
    rollouts of your own. Features mode does not call it: its tensors stay below 2 MB, and
    its training loop ran a few percent slower with it on. ``THP_MEM_ALLOC_ENABLE=0`` opts
    out.
    """
    import os

    return os.environ.setdefault("THP_MEM_ALLOC_ENABLE", "1") == "1"


def tune_allocator() -> bool:
    """Opt-in, process-wide: make glibc keep freed memory for reuse instead of unmapping it.

    Every raster step allocates a fresh ``[E, n, C, 84, 84]`` tensor (TorchRL keeps the old
    ones in rollouts); above 32 MB glibc serves each from a new ``mmap`` whose pages fault in
    on first write. Huge pages (:func:`use_huge_pages`, which a raster env turns on) already
    take most of that cost away; this goes further and disables ``mmap`` for allocations and
    heap trimming (``mallopt``), so freed buffers are reused; the process then never returns
    that memory to the OS. Returns False where it does not apply (not glibc).
    """
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    m_trim_threshold, m_mmap_max = -1, -4
    ok = mallopt(m_mmap_max, 0) == 1
    ok &= mallopt(m_trim_threshold, 2**31 - 1) == 1
    return bool(ok)
