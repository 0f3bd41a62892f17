"""Top-view RGB rendering of a traffic env, and episodes written to GIF or MP4.

Pure torch / numpy rasterisation (no display, no GUI toolkit): lanes are stamped once per
layout and resolution and cached, vehicles are splatted as filled rotated rectangles coloured
by typology, or by a per-vehicle style value in [0, 1] (blue = 0, red = 1).
"""

from __future__ import annotations

import math
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

ROAD = (70, 70, 70)
GRASS = (30, 95, 45)
LINE = (235, 235, 235)
_CACHE: dict[tuple, tuple[np.ndarray, tuple[float, float], float]] = {}


def _background(
    net, size: int, margin: float = 5.0
) -> tuple[np.ndarray, tuple[float, float], float]:
    key = (id(net), size)
    if key in _CACHE:
        return _CACHE[key]
    from microtraffic.sim.geometry import resample
    from microtraffic.sim.raster import _stamp

    pts = torch.cat([lane.points.float() for lane in net.lanes])
    lo = pts.min(0).values - margin
    hi = pts.max(0).values + margin
    span = float((hi - lo).max())
    res = span / size
    road = torch.zeros(size, size, dtype=torch.uint8)
    for lane in net.lanes:
        _stamp(road, resample(lane.points.double(), res / 2).float(), net.lane_width / 2, lo, res)
    stop = torch.zeros(size, size, dtype=torch.uint8)
    cpu = net.points.cpu()
    for r, s_line in net.yield_lines():
        k = min(int(round(s_line / net.ds)), cpu.shape[1] - 2)
        p, d = cpu[r, k], cpu[r, k + 1] - cpu[r, k]
        d = d / torch.linalg.norm(d).clamp_min(1e-6)
        normal = torch.stack([-d[1], d[0]])
        t = torch.linspace(-net.lane_width / 2, net.lane_width / 2, 24)[:, None]
        _stamp(stop, p + t * normal, max(res * 0.6, 0.2), lo, res)
    img = np.empty((size, size, 3), np.uint8)
    img[:] = GRASS
    img[road.numpy() > 0] = ROAD
    img[stop.numpy() > 0] = LINE
    img = img[::-1].copy()  # y up
    out = (img, (float(lo[0]), float(lo[1])), res)
    _CACHE[key] = out
    return out


def _style_colour(v: np.ndarray) -> np.ndarray:
    v = np.clip(np.nan_to_num(v, nan=0.5), 0.0, 1.0)[:, None]
    blue, red = np.array([40, 90, 230]), np.array([230, 50, 40])
    return ((1 - v) * blue + v * red).astype(np.uint8)


def render_top_view(
    env: Any,
    env_index: int = 0,
    size: int = 512,
    style: torch.Tensor | Sequence[float] | None = None,
) -> np.ndarray:
    """RGB ``[size, size, 3]`` uint8 top view of ``env``'s world ``env_index``.

    ``style`` (optional, one value per learner slot of all groups, or ``[E, slots]``) colours
    learning vehicles from blue (0) to red (1) instead of by typology.
    """
    while not hasattr(env, "world") and hasattr(env, "base_env"):
        env = env.base_env  # a TransformedEnv around the traffic env
    w = env.world
    if not 0 <= env_index < w.E:
        raise IndexError(f"env_index must be in [0, {w.E}), got {env_index}")
    bg, (x0, y0), res = _background(w.net, size)
    img = bg.copy()
    active = w.active[env_index].cpu().numpy()
    if not active.any():
        return img
    xy, heading = w.pose()
    xy, heading = xy[env_index].cpu().numpy(), heading[env_index].cpu().numpy()
    length, width = w.length.cpu().numpy(), w.width.cpu().numpy()
    typ = {**getattr(env, "typologies", {}), **getattr(env, "background_typologies", {})}
    names = getattr(env, "slot_typology", ["car"] * w.N)
    colours = np.array([typ[n].colour if n in typ else (200, 200, 200) for n in names], np.uint8)
    if style is not None:
        sv = torch.as_tensor(style, dtype=torch.float32)
        if sv.ndim == 2:
            sv = sv[env_index]
        sv = sv.reshape(-1).cpu().numpy()
        n_learn = getattr(env, "n_learner_slots", w.N)
        if sv.shape[0] != n_learn:
            raise ValueError(f"style must hold {n_learn} values (learner slots), got {sv.shape[0]}")
        colours[:n_learn] = _style_colour(sv)
    # splat points covering each footprint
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
    # a light front bumper shows the heading
    front = np.abs(gu - 0.5) < 0.5 / for_len * 2
    fmask = ok & np.broadcast_to(front, ok.shape)
    img[row[fmask], col[fmask]] = (250, 250, 250)
    return img


def write_video(frames: Sequence[np.ndarray], path: str | Path, fps: int = 10) -> Path:
    """Write RGB frames to ``path``: GIF always works; MP4 needs ffmpeg (imageio-ffmpeg or an
    ``ffmpeg`` binary)."""
    import imageio.v2 as imageio

    path = Path(path)
    if not frames:
        raise ValueError("no frames to write")
    suffix = path.suffix.lower()
    if suffix == ".gif":
        imageio.mimsave(path, list(frames), duration=1.0 / fps, loop=0)
    elif suffix in (".mp4", ".avi", ".mov"):
        if not ffmpeg_available():
            raise RuntimeError("writing MP4 needs ffmpeg: pip install imageio-ffmpeg, or use .gif")
        imageio.mimsave(path, list(frames), fps=fps)
    else:
        raise ValueError(f"unsupported video format {suffix!r}; expected .gif or .mp4")
    return path


def ffmpeg_available() -> bool:
    """Whether imageio can write MP4 here."""
    try:
        import imageio_ffmpeg  # noqa: F401

        return True
    except ImportError:
        return shutil.which("ffmpeg") is not None


def record_episode(
    env: Any,
    path: str | Path,
    steps: int = 200,
    policy: Callable | None = None,
    env_index: int = 0,
    size: int = 400,
    fps: int | None = None,
    style: torch.Tensor | None = None,
) -> Path:
    """Run ``env`` for ``steps`` steps (``policy`` as in ``env.rollout``; random if None) and
    write the top view of world ``env_index`` to ``path`` (GIF or MP4)."""
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    frames = []
    td = env.reset()
    frames.append(render_top_view(env, env_index, size, style))
    for _ in range(steps):
        td = policy(td) if policy is not None else env.rand_action(td)
        _, td = env.step_and_maybe_reset(td)
        frames.append(render_top_view(env, env_index, size, style))
    if fps is None:
        base = env
        while not hasattr(base, "world") and hasattr(base, "base_env"):
            base = base.base_env
        fps = max(1, round(1.0 / base.world.dt))
    return write_video(frames, path, fps)


__all__ = ["ffmpeg_available", "record_episode", "render_top_view", "write_video"]
