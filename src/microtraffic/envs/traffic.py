"""TorchRL face of the simulator: one agent group per typology, vehicles that come and go.

``batch_size`` is ``[num_envs]``. Per group ``g`` with ``n`` slots the tensordict holds
``(g, "action")``, ``(g, "observation")`` ``[E, n, F]``, in raster mode ``(g, "pixels")``
``[E, n, C, H, W]``, ``(g, "reward")`` and ``(g, "reward_terms", term)`` ``[E, n, 1]``,
``(g, "done" | "terminated" | "truncated")`` ``[E, n, 1]``, ``(g, "mask")`` ``[E, n]``,
``(g, "is_init")`` ``[E, n, 1]`` and diagnostics under ``(g, "info")``. The root done flags stay
False (the world runs on) unless ``max_steps`` is set. See ``docs/simulator.md``.

``mask`` is the validity of the transition that starts at a step: True where a vehicle will act
in the next step. It ends with the vehicle: in the output of the step where a vehicle ends
(``done``), its slot is already False unless a new vehicle spawned there, so no loss, return or
metric ever sees a transition of an empty slot.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Binary, Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from microtraffic import plugins
from microtraffic._tensordicts import built_td
from microtraffic.agents.idm import IDMParams, idm_accel
from microtraffic.agents.typologies import Typology, validate_actions
from microtraffic.envs import passive
from microtraffic.envs.reward import NEUTRAL_WEIGHTS, REWARD_TERMS, combine, reward_terms
from microtraffic.sim import layouts
from microtraffic.sim.draw import top_view
from microtraffic.sim.features import (
    LEADER_BRAKE,
    OWN_STATE,
    braking_to_leader,
    features,
    num_features,
    numeric,
)
from microtraffic.sim.layouts import RoundaboutDraw
from microtraffic.sim.network import Network, RoadNetwork, union
from microtraffic.sim.world import World, WorldConfig

OBS_MODES = ("features", "raster")
ACTION_MODES = ("discrete", "continuous")
INFO_FLAGS = ("arrived", "crashed", "timed_out")
INFO_VALUES = ("speed", "travel_time", "entry_gap")
RASTER_NUMERIC = len(OWN_STATE)
STYLE_LOW, STYLE_HIGH = np.array([40, 90, 230]), np.array([230, 50, 40])  # render: blue, red


def resolve_typology(name: str | Typology) -> Typology:
    """A typology by its registered name (``microtraffic.agent_types``), or the object itself."""
    if isinstance(name, Typology):
        return name
    if not isinstance(name, str):
        raise TypeError(f"a typology is named by a string, got {type(name).__name__}")
    try:
        return plugins.load(plugins.AGENT_TYPES, name, expect=Typology)
    except plugins.UnknownPluginError:
        available = ", ".join(plugins.names(plugins.AGENT_TYPES)) or "none"
        raise ValueError(
            f"unknown typology {name!r}; expected one of the registered agent types: {available}"
        ) from None


def _demand_curriculum(arg: Sequence[float] | None) -> tuple[float, float] | None:
    if arg is None:
        return None
    try:
        start, until = (float(x) for x in arg)  # type: ignore[union-attr]
    except (TypeError, ValueError):
        raise ValueError(f"demand_curriculum must be (start, until), two numbers, got "
                         f"{arg!r}") from None
    if not (0.0 <= start <= 1.0 and 0.0 < until <= 1.0):
        raise ValueError(f"demand_curriculum=({start!r}, {until!r}): expected a start scale "
                         "in [0, 1] and the share of the budget reaching full demand in (0, 1]")
    return start, until


def _counts(arg: Mapping[Any, int] | None, what: str) -> dict[Any, int]:
    if arg is None:
        return {}
    if not isinstance(arg, Mapping):
        raise TypeError(f"{what} must map typology names to slot counts, got {arg!r}")
    out = {}
    for name, n in arg.items():
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"{what}[{name!r}] must be an integer >= 1, got {n!r}")
        out[name] = n
    return out


class TrafficEnv(EnvBase):
    """Batched traffic environment on any compiled layout (see the module docstring).

    ``layout`` is a :class:`~microtraffic.sim.network.Network` or a
    :class:`~microtraffic.sim.network.RoadNetwork` builder (compiled here), or a sequence of
    them: one layout per environment, environment ``e`` on layout ``e % len(layout)`` unless
    ``layout_of_env`` says (:func:`~microtraffic.sim.network.union`). The world's rules
    are ``world`` (a :class:`~microtraffic.sim.world.WorldConfig`), or its fields given as
    keyword arguments (``dt``, ``density``, ``max_vehicle_steps``, ``spawn_speed``,
    ``danger_time``, ``violation_brake``, ``spawn_ahead``: defined once, there); the
    reward is :mod:`microtraffic.envs.reward`'s, with ``reward_weights`` as the env-wide
    weights, overridden per vehicle by an input ``(group, "reward_weights", term)``.
    ``background`` slots are driven by IDM (``background_driver``), or, given
    ``background_policy`` (a checkpoint path or ``"pretrained"``), by that frozen learned policy
    with the fixed ``background_style``: passive agents, which act but are no agents of the
    env and so send no updates (:mod:`microtraffic.envs.passive`). ``leader_braking`` adds one
    feature per vehicle, the braking it needs behind its leader
    (:func:`~microtraffic.sim.features.braking_to_leader`; features mode only), should the
    leader brake at ``leader_brake`` m/s^2 (default 2, the built-in car's hardest action; the
    reward's ``tailgate`` term reads the same braking).
    ``demand_curriculum`` ``(start, until)`` is a curriculum over demand while training: the
    arrival rates scaled by ``start`` at the beginning, rising linearly to the full demand once
    the share ``until`` of the budget is spent (:meth:`set_training_progress`, called by every
    A3C worker before each segment). Outside training the env runs at its full demand.
    """

    def __init__(
        self,
        layout: Network | RoadNetwork | Sequence[Network | RoadNetwork],
        *,
        num_envs: int = 1,
        typologies: Mapping[str | Typology, int] | None = None,
        obs_mode: str = "features",
        world: WorldConfig | None = None,
        action_mode: str = "discrete",
        actions: Sequence[float] | Mapping[str, Sequence[float]] | None = None,
        background: Mapping[str | Typology, int] | None = None,
        background_driver: IDMParams | None = None,
        background_policy: str | None = None,
        background_style: Mapping[str, float] | None = None,
        reward_weights: Mapping[str, float] | None = None,
        max_steps: int | None = None,
        neighbours: int = 4,
        leader_braking: bool = False,
        leader_brake: float = LEADER_BRAKE,
        demand_curriculum: Sequence[float] | None = None,
        raster_size: int = 84,
        raster_extent: float = 50.0,
        raster_frames: int = 4,
        device: torch.device | str = "cpu",
        seed: int | None = None,
        layout_of_env: torch.Tensor | Sequence[int] | None = None,
        **world_options: Any,
    ) -> None:
        if obs_mode not in OBS_MODES:
            raise ValueError(f"unknown obs_mode {obs_mode!r}; expected one of {list(OBS_MODES)}")
        if leader_braking and obs_mode != "features":
            raise ValueError(f"leader_braking=True is a feature; obs_mode={obs_mode!r} has "
                             "none (use obs_mode='features')")
        if (isinstance(leader_brake, bool) or not isinstance(leader_brake, (int, float))
                or not math.isfinite(leader_brake) or leader_brake <= 0):
            raise ValueError(f"leader_brake must be a braking rate > 0 in m/s^2, got "
                             f"{leader_brake!r}")
        if action_mode not in ACTION_MODES:
            raise ValueError(
                f"unknown action_mode {action_mode!r}; expected one of {list(ACTION_MODES)}"
            )
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        if max_steps is not None and (not isinstance(max_steps, int) or max_steps < 1):
            raise ValueError(f"max_steps must be None or an integer >= 1, got {max_steps!r}")
        self.demand_curriculum = _demand_curriculum(demand_curriculum)
        learners = _counts({"car": 8} if typologies is None else typologies, "typologies")
        if not learners:
            raise ValueError("typologies must name at least one learning typology")
        extra = _counts(background, "background")
        world = WorldConfig.resolve(world, world_options, "TrafficEnv.__init__")
        weights = dict(NEUTRAL_WEIGHTS)
        for k, w in (reward_weights or {}).items():
            if k not in REWARD_TERMS:
                raise ValueError(f"unknown reward term {k!r}; expected one of {list(REWARD_TERMS)}")
            weights[k] = float(w)
        device = torch.device(device)
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        net = _compiled(layout)

        self.num_envs = num_envs
        self.obs_mode, self.action_mode = obs_mode, action_mode
        self.max_steps = max_steps
        self.neighbours = int(neighbours)
        self.leader_braking = bool(leader_braking)
        self.leader_brake = float(leader_brake)
        self.reward_weights = weights
        self.background_driver = background_driver or IDMParams()
        # passive agents: background slots driven by a frozen learned policy instead of IDM
        self.background_policy = passive.resolve(background_policy, background_style)
        self._features: torch.Tensor | None = None  # the last step's features, all slots
        self.groups: list[str] = [
            k.name if isinstance(k, Typology) else k for k in learners
        ]
        self.typologies: dict[str, Typology] = {}
        self.group_slices: dict[str, slice] = {}
        slot_params = []
        for key, n in learners.items():
            typ = resolve_typology(key)
            g = typ.name
            if g in self.typologies:
                raise ValueError(f"typology {g!r} is listed twice")
            acts = actions.get(g) if isinstance(actions, Mapping) else actions
            if acts is not None:
                validate_actions(acts, typ.params, where=f"actions for {g!r}")
                typ = typ.with_actions(acts)
            self.typologies[g] = typ
            self.group_slices[g] = slice(len(slot_params), len(slot_params) + n)
            slot_params += [typ.params] * n
        self.n_learner_slots = len(slot_params)
        self.background_typologies: dict[str, Typology] = {}
        for g, n in extra.items():
            typ = resolve_typology(g)
            self.background_typologies[typ.name] = typ
            slot_params += [typ.params] * n
        self.slot_typology: list[str] = []
        for g, n in zip(self.groups, learners.values()):
            self.slot_typology += [g] * n
        for g, n in extra.items():
            self.slot_typology += [self.background_typologies[resolve_typology(g).name].name] * n
        self._gen = torch.Generator(device=device)
        self._gen.manual_seed(int(torch.empty((), dtype=torch.int64).random_().item())
                              if seed is None else int(seed))
        self.world = World(net, slot_params, num_envs, world, device=device,
                           generator=self._gen, layout_of_env=layout_of_env)
        self.action_values = {
            g: torch.tensor(t.actions, dtype=torch.float32, device=device)
            for g, t in self.typologies.items()
        }
        self.raster = None
        if obs_mode == "raster":
            from microtraffic.sim.raster import Rasterizer

            self.raster = Rasterizer(
                self.world, size=raster_size, extent=raster_extent, frames=raster_frames
            )
        self._last: TensorDictBase | None = None
        self._make_specs()

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        E, dev = self.num_envs, self.device
        obs, act, rew, done = {}, {}, {}, {}
        for g in self.groups:
            n = self.group_slices[g].stop - self.group_slices[g].start
            shp = (E, n)
            f = (RASTER_NUMERIC if self.obs_mode == "raster"
                 else num_features(self.neighbours, self.leader_braking))
            entries: dict[str, Any] = {
                "observation": Unbounded((E, n, f), dtype=torch.float32, device=dev),
                "mask": Categorical(2, shp, dtype=torch.bool, device=dev),
                "is_init": Categorical(2, (E, n, 1), dtype=torch.bool, device=dev),
                "reward_terms": Composite(
                    {t: Unbounded((E, n, 1), device=dev) for t in REWARD_TERMS},
                    shape=shp, device=dev,
                ),
                "info": Composite(
                    {
                        **{k: Unbounded((E, n, 1), device=dev) for k in INFO_VALUES},
                        **{k: Categorical(2, (E, n, 1), dtype=torch.bool, device=dev)
                           for k in INFO_FLAGS},
                    },
                    shape=shp, device=dev,
                ),
            }
            if self.raster is not None:
                c, h, w = self.raster.shape
                # Binary, not Bounded: 0/1 layers, and no full-size low/high tensors (a
                # Bounded one of this shape cost 20 observations' worth of memory to build)
                entries["pixels"] = Binary(shape=(E, n, c, h, w), dtype=torch.uint8, device=dev)
            obs[g] = Composite(entries, shape=shp, device=dev)
            acts = self.typologies[g].actions
            if self.action_mode == "discrete":
                a_spec = Categorical(len(acts), shp, dtype=torch.int64, device=dev)
            else:
                a_spec = Bounded(min(acts), max(acts), (E, n, 1), dtype=torch.float32, device=dev)
            act[g] = Composite(action=a_spec, shape=shp, device=dev)
            rew[g] = Composite(reward=Unbounded((E, n, 1), device=dev), shape=shp, device=dev)
            done[g] = Composite(
                {k: Categorical(2, (E, n, 1), dtype=torch.bool, device=dev)
                 for k in ("done", "terminated", "truncated")},
                shape=shp, device=dev,
            )
        for k in ("done", "terminated", "truncated"):
            done[k] = Categorical(2, (E, 1), dtype=torch.bool, device=dev)
        self.observation_spec = Composite(obs, shape=(E,), device=dev)
        self.action_spec = Composite(act, shape=(E,), device=dev)
        self.reward_spec = Composite(rew, shape=(E,), device=dev)
        self.done_spec = Composite(done, shape=(E,), device=dev)

    # ------------------------------------------------------------------ seeding
    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            seed = int(torch.empty((), dtype=torch.int64).random_().item())
        self._gen.manual_seed(int(seed))

    # ------------------------------------------------------------------ API helpers
    @property
    def dt(self) -> float:
        return self.world.dt

    @property
    def group_map(self) -> dict[str, list[str]]:
        """Agent names of each group, ``{"car": ["car_0", ..., "car_7"]}``: one per slot, in
        slot order along the group's agent dimension (what VMAS and TorchRL's
        ``PettingZooWrapper`` call ``group_map``; a slot hosts one vehicle after another)."""
        return {g: [f"{g}_{i}" for i in range(sl.stop - sl.start)]
                for g, sl in self.group_slices.items()}

    def set_target_speed(self, group: str, speed: torch.Tensor) -> None:
        """Per-agent target speed ``[E, n]`` (m/s) of the speed reward term for ``group``'s
        current vehicles (reset to the typology's cruise speed when a vehicle spawns)."""
        sl = self._slice(group)
        self.world.target_speed[:, sl] = speed.reshape(self.num_envs, -1).to(self.device)

    def set_training_progress(self, spent: float) -> None:
        """The share of the training budget spent (0-1), told by the A3C worker before every
        segment; it moves the demand along ``demand_curriculum`` (without one: nothing)."""
        if self.demand_curriculum is None:
            return
        start, until = self.demand_curriculum
        self.world.set_demand_scale(start + (1.0 - start) * min(1.0, max(0.0, spent) / until))

    def _slice(self, group: str) -> slice:
        if group not in self.group_slices:
            raise KeyError(f"unknown group {group!r}; groups: {self.groups}")
        return self.group_slices[group]

    # ------------------------------------------------------------------ reset / step
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        envs = None
        if tensordict is not None and "_reset" in tensordict.keys():
            envs = tensordict.get("_reset").reshape(self.num_envs)
            if not bool(envs.any()):
                if self._last is not None:  # only agent-level resets: the world runs on
                    return self._last.clone(recurse=False)
                envs = None
        spawned = self.world.reset(envs)
        if self.raster is not None:
            self.raster.reset(envs)
        E, N = self.num_envs, self.world.N
        zeros = torch.zeros(E, N, device=self.device)
        false = torch.zeros(E, N, dtype=torch.bool, device=self.device)
        nan = torch.full((E, N), math.nan, device=self.device)
        td = self._output(
            is_init=spawned,
            terms={t: zeros for t in REWARD_TERMS},
            reward=None,
            terminated=false,
            truncated=false,
            flags={k: false for k in INFO_FLAGS},
            values={"speed": self.world.v, "travel_time": nan, "entry_gap": nan},
            root_truncated=torch.zeros(E, 1, dtype=torch.bool, device=self.device),
            advance=False,
        )
        self._last = td
        return td

    def maybe_reset(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Reset only worlds whose root ``done`` is set: a vehicle's own end never resets the
        world (TorchRL would otherwise call ``reset`` after every arrival and then copy the
        whole tensordict to keep it unchanged)."""
        done = tensordict.get("done", None)
        if done is not None and not bool(done.any()):
            return tensordict
        return super().maybe_reset(tensordict)

    def _accelerations(self, tensordict: TensorDictBase) -> torch.Tensor:
        w = self.world
        accel = torch.zeros(self.num_envs, w.N, device=self.device)
        for g in self.groups:
            sl = self.group_slices[g]
            action = tensordict.get((g, "action"))
            if self.action_mode == "discrete":
                a = self.action_values[g][action.long().reshape(self.num_envs, -1)]
            else:
                lo, hi = self.action_values[g].min(), self.action_values[g].max()
                a = action.reshape(self.num_envs, -1).to(torch.float32).clamp(lo, hi)
            accel[:, sl] = a
            target = tensordict.get((g, "target_speed"), None)
            if target is not None:
                w.target_speed[:, sl] = target.reshape(self.num_envs, -1).to(w.target_speed)
        if w.N > self.n_learner_slots:
            bg = slice(self.n_learner_slots, w.N)
            if self.background_policy is None:
                ia = idm_accel(w.interaction, w.v, w.target_speed, w.length,
                               self.background_driver)
                accel[:, bg] = ia[:, bg]
            else:
                lb = self.background_policy.leader_braking
                brake = self.background_policy.leader_brake
                same = lb == self.leader_braking and (not lb or brake == self.leader_brake)
                feats = (self._features if self._features is not None and same
                         else features(w, self.neighbours, leader_braking=lb,
                                       leader_brake=brake))
                accel[:, bg] = self.background_policy.accelerations(feats[:, bg],
                                                                    w.active[:, bg])
        return accel

    def _weights(self, tensordict: TensorDictBase) -> dict[str, float | torch.Tensor]:
        """The env's weights, with the per-vehicle ones an input carries (a driving style's)."""
        weights: dict[str, float | torch.Tensor] = dict(self.reward_weights)
        for g in self.groups:
            given = tensordict.get((g, "reward_weights"), None)
            if given is None:
                continue
            sl = self.group_slices[g]
            for term in given.keys():
                if term not in weights:
                    raise ValueError(f"({g!r}, 'reward_weights', {term!r}): unknown reward "
                                     f"term; expected some of {list(REWARD_TERMS)}")
                value = given.get(term).reshape(self.num_envs, -1)
                if sl == slice(0, self.world.N):  # the group is every slot
                    weights[term] = value
                    continue
                base = weights[term]
                full = (base.clone() if isinstance(base, torch.Tensor) else
                        torch.full((self.num_envs, self.world.N), base, device=self.device))
                full[:, sl] = value
                weights[term] = full
        return weights

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        w = self.world
        accel = self._accelerations(tensordict)
        out = w.step(accel)
        it = w.interaction
        needed = braking_to_leader(w.v, it.leader_gap, it.leader_speed, self.leader_brake)
        terms = reward_terms(out, w.v, w.target_speed, needed, w.danger_time)
        reward = combine(terms, self._weights(tensordict))
        root_trunc = torch.zeros(self.num_envs, 1, dtype=torch.bool, device=self.device)
        truncated = out.timed_out
        if self.max_steps is not None:
            root_trunc = (w.steps >= self.max_steps)[:, None]
            truncated = truncated | (root_trunc & w.active & ~w.ending)
        terminated = out.arrived | out.crashed
        td = self._output(
            is_init=out.is_init,
            terms=terms,
            reward=reward,
            terminated=terminated,
            truncated=truncated,
            flags={"arrived": out.arrived, "crashed": out.crashed, "timed_out": out.timed_out},
            values={"speed": w.v, "travel_time": out.travel_time, "entry_gap": out.entry_gap},
            root_truncated=root_trunc,
            needed_braking=needed,
        )
        self._last = td.exclude(*[(g, "reward") for g in self.groups])
        return td

    def _output(self, *, is_init, terms, reward, terminated, truncated, flags, values,
                root_truncated, advance: bool = True,
                needed_braking: torch.Tensor | None = None) -> TensorDictBase:
        w = self.world
        E, dev = self.num_envs, self.device
        # ``present``: a vehicle is in the slot in this step (one that ends now included), so
        # its reward and info count. ``valid`` (the ``mask`` key): the transition that starts
        # here belongs to a vehicle; a vehicle's validity ends with it, so the root step after
        # its end is masked unless a new vehicle spawned there.
        present, valid = w.active, w.alive()
        if self.obs_mode == "features":
            obs = self._features = features(w, self.neighbours, leader_braking=self.leader_braking,
                                            needed_braking=needed_braking,
                                            leader_brake=self.leader_brake)
            pixels = None
        else:
            obs = numeric(w)
            pixels = self.raster.render(slice(0, self.n_learner_slots), advance=advance)
        # the values an empty slot shows as 0, masked in one pass and handed out as views
        zeroed = [terms[t] for t in REWARD_TERMS] + [values["speed"]]
        if reward is not None:
            zeroed.append(reward.float())
        cols = torch.where(present[..., None], torch.stack(zeroed, -1), 0.0)  # [E, N, M]
        done = terminated | truncated
        n_terms = len(REWARD_TERMS)
        data: dict[str, Any] = {}
        for g in self.groups:
            sl = self.group_slices[g]
            m = valid[:, sl]
            shape = m.shape
            col = cols[:, sl, None].unbind(-1)  # M views [E, n, 1]
            group: dict[str, Any] = {
                "observation": obs[:, sl],
                "mask": m,
                "is_init": is_init[:, sl, None],
                "done": done[:, sl, None],
                "terminated": terminated[:, sl, None],
                "truncated": truncated[:, sl, None],
                "reward_terms": built_td(dict(zip(REWARD_TERMS, col)), shape, dev),
                "info": built_td({
                    **{k: flags[k][:, sl, None] for k in INFO_FLAGS},
                    "speed": col[n_terms],
                    "travel_time": values["travel_time"][:, sl, None],
                    "entry_gap": values["entry_gap"][:, sl, None],
                }, shape, dev),
            }
            if reward is not None:
                group["reward"] = col[n_terms + 1]
            if pixels is not None:
                group["pixels"] = pixels[:, sl]
            data[g] = built_td(group, shape, dev)
        data["done"] = root_truncated.clone()
        data["terminated"] = torch.zeros_like(root_truncated)
        data["truncated"] = root_truncated
        return built_td(data, torch.Size([E]), self.device)

    # ------------------------------------------------------------------ rendering
    def render(self, env_index: int = 0, size: int = 512,
               style: torch.Tensor | Sequence[float] | None = None) -> np.ndarray:
        """RGB top view ``[size, size, 3]`` uint8 of world ``env_index``: vehicles in their
        typology's colour, or, given ``style`` (one value in [0, 1] per learner slot of all
        groups, or ``[E, slots]``), learning vehicles from blue (0) to red (1)."""
        typologies = {**self.typologies, **self.background_typologies}
        colours = np.array([typologies[n].colour for n in self.slot_typology], np.uint8)
        if style is not None:
            sv = torch.as_tensor(style, dtype=torch.float32)
            if sv.ndim == 2:
                sv = sv[env_index]
            sv = sv.reshape(-1).cpu().numpy()
            if sv.shape[0] != self.n_learner_slots:
                raise ValueError(f"style must hold {self.n_learner_slots} values (learner "
                                 f"slots), got {sv.shape[0]}")
            v = np.clip(np.nan_to_num(sv, nan=0.5), 0.0, 1.0)[:, None]
            colours[: self.n_learner_slots] = ((1 - v) * STYLE_LOW + v * STYLE_HIGH)
        return top_view(self.world, env_index, size, colours)


def _compiled(layout: Any) -> Network:
    """One compiled table of a layout or of a sequence of layouts (their union)."""
    def one(x: Any) -> Network:
        net = x.compile() if isinstance(x, RoadNetwork) else x
        if not isinstance(net, Network):
            raise TypeError(f"layout must be a Network or RoadNetwork (or a sequence of them), "
                            f"got {type(x).__name__}")
        return net

    if isinstance(layout, (Network, RoadNetwork)):
        return one(layout)
    if isinstance(layout, Sequence) and not isinstance(layout, str):
        nets = [one(x) for x in layout]
        return nets[0] if len(nets) == 1 else union(nets)
    return one(layout)


def _layout_kwargs(kw: dict[str, Any], names: Sequence[str]) -> dict[str, Any]:
    return {k: kw.pop(k) for k in list(kw) if k in names}


def make_roundabout(
    num_envs: int = 1,
    typologies: Mapping[str, int] | None = None,
    obs_mode: str = "features",
    arms: int | None = None,
    radius: float | None = None,
    arm_length: float | Sequence[float] | None = None,
    draw: RoundaboutDraw | Mapping[str, Any] | bool | None = None,
    layouts: int = 16,
    layout_seed: int | None = None,
    **kwargs: Any,
) -> TrafficEnv:
    """Single-lane roundabout (default: three arms, ring radius 15 m, 40 m arms, 8 cars).

    ``draw`` (a :class:`~microtraffic.sim.layouts.RoundaboutDraw`, a mapping of its fields, or
    True for its defaults) instead draws ``layouts`` roundabouts from that distribution with
    ``layout_seed`` (default: the env's ``seed``, else the global torch generator) and spreads
    them over the lanes, so one batch trains on many layouts. ``arms``, ``radius``,
    ``arm_length``, ``angles`` then clash with it: give a layout or a draw, not both.
    """
    lay = _layout_kwargs(kwargs, ("lane_width", "angles"))
    lane_width = float(lay.get("lane_width", 3.5))
    if draw is not None and draw is not False:
        fixed = {k: v for k, v in (("arms", arms), ("radius", radius),
                                   ("arm_length", arm_length), ("angles", lay.get("angles")))
                 if v is not None}
        if fixed:
            raise ValueError(f"give a layout ({', '.join(fixed)}) or a draw, not both "
                             f"(draw=False runs the layout alone)")
        if layout_seed is None:
            seed = kwargs.get("seed")
            layout_seed = (int(seed) if seed is not None
                           else int(torch.randint(2**31 - 1, (1,)).item()))
        if isinstance(layouts, bool) or not isinstance(layouts, int) or layouts < 1:
            raise ValueError(f"layouts must be an integer >= 1, got {layouts!r}")
        net = _cached_draw(RoundaboutDraw.of(draw), layouts, int(layout_seed), lane_width,
                           used=min(layouts, num_envs))
        return TrafficEnv(net, num_envs=num_envs, typologies=typologies, obs_mode=obs_mode,
                          **kwargs)
    net = _cached_roundabout(3 if arms is None else arms,
                             15.0 if radius is None else float(radius),
                             _hashable(40.0 if arm_length is None else arm_length),
                             lane_width,
                             tuple(lay["angles"]) if lay.get("angles") is not None else None)
    return TrafficEnv(net, num_envs=num_envs, typologies=typologies, obs_mode=obs_mode, **kwargs)


def make_intersection(
    num_envs: int = 1,
    typologies: Mapping[str, int] | None = None,
    obs_mode: str = "features",
    arms: int = 4,
    arm_length: float = 40.0,
    **kwargs: Any,
) -> TrafficEnv:
    """Unsignalised four-arm intersection: major road east-west, give way from north/south."""
    lay = _layout_kwargs(kwargs, ("lane_width",))
    net = _cached_intersection(arms, float(arm_length), float(lay.get("lane_width", 3.5)))
    return TrafficEnv(net, num_envs=num_envs, typologies=typologies, obs_mode=obs_mode, **kwargs)


# what the factories take through **kwargs, so a misspelt name fails before anything is built
make_roundabout.accepted_kwargs = plugins.forwarded_kwargs(  # type: ignore[attr-defined]
    make_roundabout, TrafficEnv, WorldConfig, extra=("lane_width", "angles"))
# the keyword arguments that name one layout: an override of them replaces a recipe's draw
make_roundabout.layout_kwargs = ("arms", "radius", "arm_length", "angles")  # type: ignore[attr-defined]
make_intersection.accepted_kwargs = plugins.forwarded_kwargs(  # type: ignore[attr-defined]
    make_intersection, TrafficEnv, WorldConfig, extra=("lane_width",))
# the options only features mode has: an override of obs_mode drops a recipe's values of them
make_roundabout.feature_kwargs = ("leader_braking",)  # type: ignore[attr-defined]
make_intersection.feature_kwargs = ("leader_braking",)  # type: ignore[attr-defined]

_CACHE: dict[tuple, Network] = {}  # compiled layouts, and unions of drawn ones


def _hashable(x: float | Sequence[float]) -> float | tuple[float, ...]:
    return float(x) if isinstance(x, (int, float)) else tuple(float(v) for v in x)


def _cached_roundabout(arms, radius, arm_length, lane_width, angles) -> Network:
    key = ("roundabout", arms, radius, arm_length, lane_width, angles)
    if key not in _CACHE:
        _CACHE[key] = layouts.roundabout(arms, radius, arm_length, lane_width, angles)
    return _CACHE[key]


def _cached_draw(draw: RoundaboutDraw, count: int, seed: int, lane_width: float,
                 used: int) -> Network:
    """The union of the first ``used`` of ``count`` drawn layouts: lane ``e`` drives layout
    ``e % count``, so fewer lanes than layouts never reach the others (not compiled)."""
    key = ("draw", draw, count, seed, lane_width, used)
    if key not in _CACHE:
        _CACHE[key] = union([layouts.roundabout(**kw, lane_width=lane_width)
                             for kw in draw.samples(count, seed)[:used]])
    return _CACHE[key]


def _cached_intersection(arms, arm_length, lane_width) -> Network:
    key = ("intersection", arms, arm_length, lane_width)
    if key not in _CACHE:
        _CACHE[key] = layouts.intersection(arms, arm_length, lane_width)
    return _CACHE[key]


__all__ = ["TrafficEnv", "make_intersection", "make_roundabout", "resolve_typology"]
