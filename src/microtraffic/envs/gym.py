"""The built-in ``gym`` env plugin: any gymnasium id as a TorchRL env.

``num_envs > 1`` builds a synchronous gymnasium vector env with autoreset disabled and wraps it
with TorchRL's ``GymWrapper``: TorchRL then resets finished lanes itself through its partial
``_reset`` mask. (``GymEnv(id, num_envs=N)`` builds an async vector env in next-step autoreset
mode, which torchrl 0.14 mishandles: the step after each episode end is a fake transition.)
"""

from __future__ import annotations

from typing import Any

import gymnasium
from torchrl.envs import EnvBase, GymEnv, GymWrapper


def make_gym_env(
    id: str,
    num_envs: int | None = None,
    *,
    seed: int | None = None,
    device: str = "cpu",
    **kwargs: Any,
) -> EnvBase:
    """Build gymnasium env ``id``; ``num_envs`` lanes share one batch dimension.

    Extra ``kwargs`` go to ``gymnasium.make``.
    """
    if id not in gymnasium.registry:
        raise ValueError(f"unknown gymnasium id {id!r}; see gymnasium.registry for the ids")
    if num_envs is not None and (not isinstance(num_envs, int) or num_envs < 1):
        raise ValueError(f"num_envs={num_envs!r}; expected a positive integer or None")
    if num_envs is None:
        env: EnvBase = GymEnv(id, device=device, **kwargs)
    else:
        vec = gymnasium.vector.SyncVectorEnv(
            [lambda: gymnasium.make(id, **kwargs) for _ in range(num_envs)],
            autoreset_mode=gymnasium.vector.AutoresetMode.DISABLED,
        )
        env = GymWrapper(vec, device=device)
    if seed is not None:
        env.set_seed(seed)
    return env
