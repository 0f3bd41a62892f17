"""Episodes of a traffic env written to GIF or MP4, from its top-view pictures.

The pictures themselves are the env's (``TrafficEnv.render``, drawn by
:mod:`microtraffic.sim.draw`): vehicles coloured by typology, or by a per-vehicle style value
in [0, 1] (blue = 0, red = 1).
"""

from __future__ import annotations

import shutil
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch


def _traffic_env(env: Any) -> Any:
    while not hasattr(env, "world") and hasattr(env, "base_env"):
        env = env.base_env  # a TransformedEnv around the traffic env
    return env


def render_top_view(
    env: Any,
    env_index: int = 0,
    size: int = 512,
    style: torch.Tensor | Sequence[float] | None = None,
) -> np.ndarray:
    """RGB ``[size, size, 3]`` uint8 top view of world ``env_index`` of a traffic env (or of a
    ``TransformedEnv`` around one); see ``TrafficEnv.render``."""
    return _traffic_env(env).render(env_index=env_index, size=size, style=style)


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
        fps = max(1, round(1.0 / _traffic_env(env).world.dt))
    return write_video(frames, path, fps)


__all__ = ["ffmpeg_available", "record_episode", "render_top_view", "write_video"]
