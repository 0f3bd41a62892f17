"""Planar geometry helpers: polylines with arc length, and batched oriented-rectangle overlap.

Everything here is plain torch so that layouts can be built on any device and the overlap test
runs batched over environments and vehicle pairs inside the simulator step.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor

Point = Sequence[float]


def _as_points(points: Tensor | Sequence[Point]) -> Tensor:
    pts = torch.as_tensor(points, dtype=torch.float64)
    if pts.ndim != 2 or pts.shape[-1] != 2 or pts.shape[0] < 2:
        raise ValueError(
            f"a polyline needs at least 2 points of shape [P, 2], got {tuple(pts.shape)}"
        )
    if not torch.isfinite(pts).all():
        raise ValueError("polyline points must be finite")
    return pts


def line(start: Point, end: Point, step: float = 1.0) -> Tensor:
    """Straight polyline from ``start`` to ``end`` with points about ``step`` metres apart."""
    p0 = torch.as_tensor(start, dtype=torch.float64)
    p1 = torch.as_tensor(end, dtype=torch.float64)
    n = max(2, math.ceil(float(torch.linalg.norm(p1 - p0)) / step) + 1)
    t = torch.linspace(0.0, 1.0, n, dtype=torch.float64)[:, None]
    return p0 + t * (p1 - p0)


def arc(
    center: Point, radius: float, start_angle: float, end_angle: float, step: float = 1.0
) -> Tensor:
    """Circular arc (angles in radians; counter-clockwise when ``end_angle > start_angle``)."""
    if radius <= 0:
        raise ValueError(f"arc radius must be > 0, got {radius}")
    n = max(2, math.ceil(abs(end_angle - start_angle) * radius / step) + 1)
    ang = torch.linspace(start_angle, end_angle, n, dtype=torch.float64)
    c = torch.as_tensor(center, dtype=torch.float64)
    return c + radius * torch.stack([ang.cos(), ang.sin()], -1)


def bezier(p0: Point, p1: Point, p2: Point, step: float = 1.0) -> Tensor:
    """Quadratic Bezier curve; tangent to ``p0->p1`` at the start and ``p1->p2`` at the end."""
    a, b, c = (torch.as_tensor(p, dtype=torch.float64) for p in (p0, p1, p2))
    approx = float(torch.linalg.norm(b - a) + torch.linalg.norm(c - b))
    n = max(3, math.ceil(approx / step) + 1)
    t = torch.linspace(0.0, 1.0, n, dtype=torch.float64)[:, None]
    return (1 - t) ** 2 * a + 2 * (1 - t) * t * b + t**2 * c


def cumulative_length(points: Tensor) -> Tensor:
    """Arc length at every vertex of a polyline, starting at 0."""
    seg = torch.linalg.norm(points[1:] - points[:-1], dim=-1)
    return torch.cat([seg.new_zeros(1), seg.cumsum(0)])


def resample(points: Tensor, ds: float) -> Tensor:
    """Points at arc positions ``0, ds, 2 ds, ...`` up to the end (the last one clamped)."""
    cum = cumulative_length(points)
    total = float(cum[-1])
    n = math.floor(total / ds) + 1
    s = torch.arange(n, dtype=points.dtype) * ds
    if float(s[-1]) < total - 1e-9:
        s = torch.cat([s, s.new_tensor([total])])
    idx = torch.searchsorted(cum, s, right=True).clamp(1, len(cum) - 1)
    s0, s1 = cum[idx - 1], cum[idx]
    f = ((s - s0) / (s1 - s0).clamp_min(1e-12))[:, None]
    return points[idx - 1] * (1 - f) + points[idx] * f


def segment_intersections(a: Tensor, b: Tensor) -> list[tuple[float, float]]:
    """Arc positions ``(s_a, s_b)`` where polylines ``a`` and ``b`` cross each other."""
    ca, cb = cumulative_length(a), cumulative_length(b)
    p, r = a[:-1, None, :], (a[1:] - a[:-1])[:, None, :]
    q, s = b[None, :-1, :], (b[1:] - b[:-1])[None, :, :]

    def cross(u: Tensor, v: Tensor) -> Tensor:
        return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]

    denom = cross(r, s)
    qp = q - p
    ok = denom.abs() > 1e-12
    t = torch.where(ok, cross(qp, s) / torch.where(ok, denom, 1.0), -1.0)
    u = torch.where(ok, cross(qp, r) / torch.where(ok, denom, 1.0), -1.0)
    hit = ok & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)
    out: list[tuple[float, float]] = []
    for i, j in hit.nonzero().tolist():
        sa = float(ca[i] + t[i, j] * (ca[i + 1] - ca[i]))
        sb = float(cb[j] + u[i, j] * (cb[j + 1] - cb[j]))
        if all(abs(sa - x) > 0.5 or abs(sb - y) > 0.5 for x, y in out):
            out.append((sa, sb))
    return out


def rectangles_overlap(
    center: Tensor, heading: Tensor, half_length: Tensor, half_width: Tensor
) -> Tensor:
    """Pairwise overlap of oriented rectangles by the separating-axis test.

    ``center`` is ``[..., N, 2]``, the others ``[..., N]`` (half sizes may also be ``[N]``).
    Returns a bool ``[..., N, N]`` with a False diagonal.
    """
    c, s = heading.cos(), heading.sin()
    ux, uy, nx, ny = c, s, -s, c
    hl = half_length.expand_as(heading)
    hw = half_width.expand_as(heading)
    dx = center[..., None, :, 0] - center[..., :, None, 0]
    dy = center[..., None, :, 1] - center[..., :, None, 1]
    # rows i = first rectangle, columns j = second rectangle
    uxi, uyi, nxi, nyi = ux[..., :, None], uy[..., :, None], nx[..., :, None], ny[..., :, None]
    uxj, uyj, nxj, nyj = ux[..., None, :], uy[..., None, :], nx[..., None, :], ny[..., None, :]
    hli, hwi = hl[..., :, None], hw[..., :, None]
    hlj, hwj = hl[..., None, :], hw[..., None, :]
    uu = (uxi * uxj + uyi * uyj).abs()
    un = (uxi * nxj + uyi * nyj).abs()
    nu = (nxi * uxj + nyi * uyj).abs()
    nn = (nxi * nxj + nyi * nyj).abs()
    sep = (dx * uxi + dy * uyi).abs() >= hli + hlj * uu + hwj * un
    sep |= (dx * nxi + dy * nyi).abs() >= hwi + hlj * nu + hwj * nn
    sep |= (dx * uxj + dy * uyj).abs() >= hlj + hli * uu + hwi * nu
    sep |= (dx * nxj + dy * nyj).abs() >= hwj + hli * un + hwi * nn
    out = ~sep
    n = heading.shape[-1]
    eye = torch.eye(n, dtype=torch.bool, device=heading.device)
    return out & ~eye


def stamp(raster: Tensor, pts: Tensor, radius: float, origin: Tensor, res: float) -> None:
    """Mark every cell of ``raster [H, W]`` within ``radius`` (m) of any of ``pts [P, 2]``
    (cell ``[i, j]`` covers ``origin + res * (j, i)``): lanes and lines drawn as disks along
    densely resampled points, for the rasters and the top view alike."""
    H, W = raster.shape
    r = math.ceil(radius / res)
    off = torch.arange(-r, r + 1)
    oy, ox = torch.meshgrid(off, off, indexing="ij")
    keep = (ox**2 + oy**2) * res * res <= radius * radius + 1e-9
    ox, oy = ox[keep], oy[keep]
    cx = ((pts[:, 0] - origin[0]) / res).round().long()
    cy = ((pts[:, 1] - origin[1]) / res).round().long()
    xs = (cx[:, None] + ox[None]).reshape(-1)
    ys = (cy[:, None] + oy[None]).reshape(-1)
    ok = (xs >= 0) & (xs < W) & (ys >= 0) & (ys < H)
    raster[ys[ok], xs[ok]] = 1



def rectangles_overlap_paired(
    center_a: Tensor, heading_a: Tensor, half_length_a: Tensor | float,
    half_width_a: Tensor | float, center_b: Tensor, heading_b: Tensor,
    half_length_b: Tensor | float, half_width_b: Tensor | float,
) -> Tensor:
    """Whether rectangle ``a`` overlaps rectangle ``b``, element-wise: centres ``[..., 2]``,
    headings and half sizes broadcastable to ``[...]`` (separating-axis test). The paired form
    of :func:`rectangles_overlap`, for sweeping one footprint along a route against another
    route's swept path."""
    ca, sa = heading_a.cos(), heading_a.sin()
    cb, sb = heading_b.cos(), heading_b.sin()
    d = center_b - center_a
    dx, dy = d[..., 0], d[..., 1]
    uu = (ca * cb + sa * sb).abs()  # a's forward against b's forward
    un = (sa * cb - ca * sb).abs()  # a's forward against b's normal
    nn = uu
    nu = un
    sep = (dx * ca + dy * sa).abs() >= half_length_a + half_length_b * uu + half_width_b * un
    sep |= (dy * ca - dx * sa).abs() >= half_width_a + half_length_b * nu + half_width_b * nn
    sep |= (dx * cb + dy * sb).abs() >= half_length_b + half_length_a * uu + half_width_a * nu
    sep |= (dy * cb - dx * sb).abs() >= half_width_b + half_length_a * un + half_width_a * nn
    return ~sep
