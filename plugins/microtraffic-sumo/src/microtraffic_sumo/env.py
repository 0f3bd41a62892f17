"""TorchRL envs over Eclipse SUMO with the keys and specs of microtraffic's traffic envs.

:class:`SumoEnv` runs one SUMO simulation through libsumo (in-process; libsumo holds one
simulation per process, so ``num_envs`` is 1 and parallelism comes from worker processes, as
A3C's workers are). It has exactly the entries of ``make("roundabout", obs_mode="features")``
-- ``(group, "observation")`` ``[1, n, 8 + 7 k]`` with the same meaning, ``mask``, ``is_init``,
per-vehicle ``done``/``terminated``/``truncated``, ``reward``, ``reward_terms`` with the same
term names, ``info`` -- so a model trained in microtraffic drives here unchanged, and the
``style`` transform works on it.

* **Geometry.** The SUMO network becomes microtraffic's compiled routes
  (:mod:`microtraffic_sumo.netfile`); SUMO positions map onto route arc length, and
  microtraffic's own code computes relations, features and reward terms
  (:mod:`microtraffic_sumo.state`).
* **Drivers.** As in microtraffic, a world has a fixed number of slots: ``typologies``'
  learner slots and ``background`` slots of SUMO drivers (microtraffic's background cars,
  observed by the learners). Learners are under external control: speed mode 0 (no safety
  checks, no right of way), no lane changes, and at every SUMO step their speed is set to
  follow the chosen acceleration (``v <- clip(v + a h, 0, v_max)`` every ``sumo_step`` h,
  with SUMO's ballistic position update: the trajectory of microtraffic's integrator).
  With ``drivers="sumo"`` the learner slots' vehicles are SUMO drivers too, of the style the
  ``style`` transform gives them (the SUMO baseline, measured by the same metrics).
* **Demand.** Without route files, microtraffic's: Poisson arrivals at every entry
  (``density`` vehicles/s or ``demand`` vehicles/h per entry), a uniformly random route from
  that entry, waiting off the map (at most 8 per entry, more are lost) until a slot is free;
  the earliest waiting arrival takes a random free slot and is handed to SUMO, which inserts
  it when the entry is clear (at most one pending per entry), at ``spawn_speed`` (a SUMO
  driver: at most its target) with its rear at the lane's start. One arrival per entry at a
  reset, as microtraffic seeds its worlds. Arrival times, routes and the SUMO drivers' styles
  come from the env's own generator, apart from the slot draws, so runs with the same seed
  see the same arrivals whoever drives. With ``route_files``: SUMO's own demand; a departing
  vehicle takes a free learner slot, else a background slot.
* **Ends.** A vehicle arrives when SUMO has it arrive, crashes when SUMO reports a collision
  (physical contact: ``--collision.mingap-factor 0``, junctions included; both vehicles are
  removed), and times out after ``max_vehicle_steps`` (removed at the next step). Its slot
  stays empty for a step, as in microtraffic.
* **Resets** reload the simulation (``libsumo.load``) with a new SUMO seed; SUMO is started
  once per process.

Approximations (see the README): vehicles are matched to compiled routes (one on a route the
compiler did not keep is not observed, and counted in ``untracked``); every vehicle is taken
as a car of the learners' size for the conflict geometry; a vehicle that crashed or arrived
within a step keeps its state of the step's start, carried on at its speed, for its final
output; SUMO drivers of the slots get the style the transform drew one step after they spawn
(it reaches the env with the next action).
"""

from __future__ import annotations

import hashlib
import math
import os
import random
import re
import shutil
import tempfile
import weakref
import xml.etree.ElementTree as ET
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from microtraffic import plugins
from microtraffic.agents.typologies import Typology, validate_actions
from microtraffic.envs.reward import NEUTRAL_WEIGHTS, REWARD_TERMS, combine, reward_terms
from microtraffic.envs.traffic import INFO_FLAGS, INFO_VALUES, resolve_typology
from microtraffic.sim.features import braking_to_leader, features, num_features
from microtraffic.sim.network import DIVERGE
from microtraffic.sim.world import StepOutput, WorldConfig
from microtraffic.transforms.style import DEFAULT_RANGES
from microtraffic_sumo import netgen
from microtraffic_sumo.netfile import RouteMap, compile_net, read_net
from microtraffic_sumo.state import SumoState, events
from microtraffic_sumo.tools import SumoError, binary, preflight, sumo_home
from microtraffic_sumo.vtypes import DRIVER_TYPE, LEARNER_TYPE, Style, style_attributes, vtype_xml

__all__ = ["SumoEnv", "make_sumo", "make_sumo_roundabout", "OUTPUT_KINDS", "no_uturn",
           "process_counts"]

DRIVERS = ("learned", "sumo")
OUTPUT_KINDS = ("tripinfo", "collisions", "ssm")
SSM_MEASURES = "TTC PET"
SSM_THRESHOLDS = "3.0 2.0"  # s: a conflict is logged while its TTC < 3 s or PET < 2 s
ARRIVAL_LOG = 10_000  # generated arrivals (time, route) kept per episode, for checks
WAITING_PER_ENTRY = 8  # arrivals that may wait off the map per entry (microtraffic's rule)
DEFAULT_STYLE = (0.5, 8.0)  # a SUMO driver without a style: mid aggressiveness, car cruise


class _Process:
    """libsumo's one simulation in this process, the env that holds it, and counters."""

    module: Any = None
    owner: weakref.ReferenceType[SumoEnv] | None = None
    starts = 0  # SUMO started in this process (a reset reloads instead)
    loads = 0  # reloads (libsumo.load)


def _libsumo() -> Any:
    if _Process.module is None:
        sumo_home()  # sets SUMO_HOME (so SUMO validates XML) before libsumo reads it
        import libsumo

        _Process.module = libsumo
    return _Process.module


def process_counts() -> dict[str, int]:
    """How often SUMO was started and reloaded in this process."""
    return {"starts": _Process.starts, "loads": _Process.loads}


_ROUTE_CACHE: dict[tuple, RouteMap] = {}
_PREFLIGHTED: set[tuple[str, ...]] = set()


def _compiler_version() -> str:
    """Hash of microtraffic's compiler sources: a cached compile is stale when they change."""
    import microtraffic.sim.geometry as geometry
    import microtraffic.sim.network as network

    digest = hashlib.sha256()
    for module in (network, geometry):
        digest.update(Path(str(module.__file__)).read_bytes())
    return digest.hexdigest()[:16]


def _route_map(net_file: Path, route_filter: Callable[[list[str]], bool] | None,
               filter_key: str | None, max_routes: int, diverge_zones: bool) -> RouteMap:
    """The compiled routes of a net file, cached in the process and, when the filter has a
    key, on disk (compiling is the slow part: seconds for a roundabout)."""
    data = net_file.read_bytes()
    key = (hashlib.sha256(data).hexdigest()[:20], filter_key, max_routes, diverge_zones)
    if route_filter is not None and filter_key is None:
        key = (*key, id(route_filter))
    if key in _ROUTE_CACHE:
        return _ROUTE_CACHE[key]
    disk = None
    if route_filter is None or filter_key is not None:
        name = hashlib.sha256(repr((key, _compiler_version())).encode()).hexdigest()[:20]
        disk = netgen.cache_dir() / f"routes-{name}.pt"
        if disk.is_file():
            try:
                rm = torch.load(disk, weights_only=False)
                if isinstance(rm, RouteMap):
                    _ROUTE_CACHE[key] = rm
                    return rm
            except Exception:  # a damaged cache file is rebuilt
                pass
    rm = compile_net(read_net(net_file), route_filter=route_filter, max_routes=max_routes)
    if not diverge_zones and rm.network.c_kind is not None:
        net = rm.network
        net.c_valid &= net.c_kind != DIVERGE
        net.extras.clear()
    if disk is not None:
        tmp = disk.with_suffix(f".{os.getpid()}.tmp")
        torch.save(rm, tmp)
        os.replace(tmp, disk)
    _ROUTE_CACHE[key] = rm
    return rm


def _check_xml(path: Path) -> None:
    """A SUMO input file exists and is well-formed XML (SUMO may crash on one that is not)."""
    if not path.is_file():
        raise FileNotFoundError(f"no SUMO input file at {str(path)!r}")
    try:
        for _ in ET.iterparse(path):
            pass
    except ET.ParseError as err:
        raise ValueError(f"{str(path)!r} is not a valid SUMO input file: malformed XML "
                         f"({err})") from None


class SumoEnv(EnvBase):
    """One SUMO simulation as a microtraffic traffic env (see the module docstring).

    Args mirror :class:`microtraffic.envs.traffic.TrafficEnv` where they mean the same
    (``typologies``, ``world`` or its fields as keywords, ``action_mode``, ``actions``,
    ``reward_weights``, ``max_steps``, ``neighbours``, ``leader_braking``, ``seed``); the
    others:

    * ``net_file``: a SUMO ``.net.xml``; ``route_files``, ``additional_files``: SUMO's own
      demand and extras (without route files, the env generates the demand);
    * ``drivers``: ``"learned"`` (learner slots under external control) or ``"sumo"`` (SUMO
      drives them too: the baseline);
    * ``background``: slots of SUMO drivers besides the learners', as a count or
      ``{typology: count}`` like ``TrafficEnv``'s (default: none with generated demand, as
      many as the lanes hold with route files); ``background_style``: their fixed
      ``{"aggressiveness", "target_speed"}`` (default: drawn per vehicle from the style
      transform's ranges);
    * ``sumo_step``: SUMO's step length (s), a divisor of ``dt``; ``speed_limit``: the lane
      speed that targets are relative to in the SUMO drivers' ``speedFactor`` (default: the
      median lane speed);
    * ``route_filter`` (with a ``route_filter_key`` naming it for the compile cache): keep
      the compiled routes whose normal edge ids it accepts; ``max_routes``;
      ``diverge_zones``: keep microtraffic's shared-space zones at slow diverges;
    * ``outputs``: a folder for SUMO's tripinfo, collision and SSM (TTC, PET) outputs, one
      file of each per episode (:func:`microtraffic_sumo.outputs.summarise` reads them);
    * ``sumo_options``: more SUMO command-line options.
    """

    def __init__(
        self,
        net_file: str | os.PathLike[str],
        *,
        route_files: Sequence[str | os.PathLike[str]] | None = None,
        additional_files: Sequence[str | os.PathLike[str]] | None = None,
        num_envs: int = 1,
        typologies: Mapping[str | Typology, int] | None = None,
        obs_mode: str = "features",
        world: WorldConfig | None = None,
        action_mode: str = "discrete",
        actions: Sequence[float] | Mapping[str, Sequence[float]] | None = None,
        drivers: str = "learned",
        background: int | Mapping[str | Typology, int] | None = None,
        background_style: Mapping[str, float] | None = None,
        driver_params: Mapping[str, Any] | None = None,
        reward_weights: Mapping[str, float] | None = None,
        max_steps: int | None = None,
        neighbours: int = 4,
        leader_braking: bool = False,
        sumo_step: float = 0.1,
        speed_limit: float | None = None,
        route_filter: Callable[[list[str]], bool] | None = None,
        route_filter_key: str | None = None,
        max_routes: int = 64,
        diverge_zones: bool = True,
        outputs: str | os.PathLike[str] | None = None,
        sumo_options: Sequence[str] = (),
        device: torch.device | str = "cpu",
        seed: int | None = None,
        **world_options: Any,
    ) -> None:
        if isinstance(num_envs, bool) or num_envs != 1:
            raise ValueError(
                f"num_envs={num_envs!r}: libsumo runs one SUMO simulation per process, so a "
                "SUMO env has num_envs=1; run more in parallel as separate processes (A3C "
                "workers, or torchrl.envs.ParallelEnv)")
        if obs_mode != "features":
            raise ValueError(f"obs_mode={obs_mode!r}: SUMO envs observe features only "
                             "(obs_mode='features')")
        if action_mode not in ("discrete", "continuous"):
            raise ValueError(f"unknown action_mode {action_mode!r}; expected one of "
                             "['discrete', 'continuous']")
        if drivers not in DRIVERS:
            raise ValueError(f"unknown drivers {drivers!r}; expected one of {list(DRIVERS)}")
        if isinstance(background, Mapping):
            if len(background) > 1:
                raise ValueError(f"background={background!r}: SUMO drivers have one typology")
            background = sum(background.values()) if background else None
        if background is not None and (isinstance(background, bool) or not isinstance(
                background, int) or background < 0):
            raise ValueError(f"background must be an integer >= 0, got {background!r}")
        if max_steps is not None and (isinstance(max_steps, bool) or not isinstance(
                max_steps, int) or max_steps < 1):
            raise ValueError(f"max_steps must be None or an integer >= 1, got {max_steps!r}")
        if torch.device(device).type != "cpu":
            raise ValueError(f"device={device!r}: SUMO envs run on the CPU")
        world = WorldConfig.resolve(world, world_options, "SumoEnv.__init__")
        if route_files and (world.density is not None or world.demand is not None):
            raise ValueError("with route_files the demand is SUMO's own; drop density/demand "
                             "(or drop route_files to let the env generate the demand)")
        substeps = round(world.dt / sumo_step) if sumo_step > 0 else 0
        if substeps < 1 or abs(substeps * sumo_step - world.dt) > 1e-6:
            raise ValueError(f"sumo_step={sumo_step!r} must divide dt={world.dt!r} (SUMO steps "
                             "per decision)")
        learners = dict(typologies or {"car": 8})
        if len(learners) != 1:
            raise ValueError(f"typologies={typologies!r}: a SUMO env has one learning typology")
        ((key, n_slots),) = learners.items()
        if isinstance(n_slots, bool) or not isinstance(n_slots, int) or n_slots < 1:
            raise ValueError(f"typologies[{key!r}] must be an integer >= 1, got {n_slots!r}")
        weights = dict(NEUTRAL_WEIGHTS)
        for term, w in (reward_weights or {}).items():
            if term not in REWARD_TERMS:
                raise ValueError(f"unknown reward term {term!r}; expected one of "
                                 f"{list(REWARD_TERMS)}")
            weights[term] = float(w)
        if background_style is not None:
            bad = sorted(set(background_style) - set(DEFAULT_RANGES))
            if bad:
                raise ValueError(f"background_style: unknown style key(s) {bad}; expected "
                                 f"{list(DEFAULT_RANGES)}")
        super().__init__(device="cpu", batch_size=torch.Size([1]))

        typ = resolve_typology(key)
        acts = actions.get(typ.name) if isinstance(actions, Mapping) else actions
        if acts is not None:
            validate_actions(acts, typ.params, where=f"actions for {typ.name!r}")
            typ = typ.with_actions(acts)
        self.typology = typ
        self.groups = [typ.name]
        self.typologies = {typ.name: typ}
        self.group_slices = {typ.name: slice(0, n_slots)}
        self.n_learner_slots = n_slots
        self.num_envs = 1
        self.obs_mode, self.action_mode = obs_mode, action_mode
        self.config = world
        self.max_steps = max_steps
        self.neighbours = int(neighbours)
        self.leader_braking = bool(leader_braking)
        self.reward_weights = weights
        self.drivers = drivers
        self.background_style = dict(background_style) if background_style else None
        self.driver_params = {str(k): str(v) for k, v in (driver_params or {}).items()}
        self.sumo_step = float(sumo_step)
        self.substeps = substeps
        self.action_values = {typ.name: torch.tensor(typ.actions, dtype=torch.float32)}

        self.net_file = Path(net_file)
        sumo_net = read_net(self.net_file)  # checked before SUMO ever reads it
        self.routes = _route_map(self.net_file, route_filter, route_filter_key, max_routes,
                                 diverge_zones)
        net = self.routes.network
        speeds = sorted(lane.speed for lane in sumo_net.lanes.values() if not lane.internal)
        self.speed_limit = float(speed_limit) if speed_limit else speeds[len(speeds) // 2]
        capacity = int(net.lane_capacity_m // (typ.params.length + 2.0))
        if n_slots > capacity:
            raise ValueError(f"{n_slots} vehicle slots do not fit on this network: its lanes "
                             f"({net.lane_capacity_m:.0f} m) hold at most {capacity} cars")
        if background is None:
            background = 0 if not route_files else max(4, capacity - n_slots)
        self.n_background_slots = int(background)
        self.state = SumoState(net, n_slots + self.n_background_slots,
                               world.max_vehicle_steps, (typ.params.length, typ.params.width))
        self._route_files = [Path(p) for p in (route_files or [])]
        self._additional = [Path(p) for p in (additional_files or [])]
        for p in [*self._route_files, *self._additional]:
            _check_xml(p)
        self.generated_demand = not self._route_files
        # the routes SUMO knows: one per distinct edge sequence of the compiled routes
        self._sumo_routes: dict[tuple[str, ...], str] = {}
        for edges in self.routes.edges:
            self._sumo_routes.setdefault(edges, f"mt_r{len(self._sumo_routes)}")
        entry_edges = dict.fromkeys(sumo_net.lanes[name].edge for name in net.entry_lanes)
        self._entry_routes = [[rid for edges, rid in self._sumo_routes.items()
                               if edges[0] == edge] for edge in entry_edges]
        self.arrival_rates = world.arrival_rates([None] * len(self._entry_routes))
        self.outputs = Path(outputs) if outputs is not None else None
        self._work = Path(tempfile.mkdtemp(prefix="microtraffic-sumo-"))
        self._finalizer = weakref.finalize(self, shutil.rmtree, self._work, True)
        self._own_routes = self._work / "microtraffic.rou.xml"
        self._write_own_routes()
        self.sumo_options = [str(x) for x in sumo_options]
        self._rng = random.Random()  # demand: arrivals, routes, SUMO drivers' styles
        self._slot_rng = random.Random()  # which free slot an admitted arrival takes
        self._set_seed(seed)
        self.episode = -1
        self.untracked = 0  # vehicles that fitted no compiled route or slot (not observed)
        self.lost = 0  # generated arrivals that found their entry's waiting line full
        self._running = False
        self._now = 0.0
        self._last: TensorDictBase | None = None
        self._make_specs()
        checked = tuple(self._args(outputs=False))
        if checked not in _PREFLIGHTED:
            preflight(self._args(outputs=False, seed=0),
                      what=f"SUMO on {str(self.net_file)!r}")
            _PREFLIGHTED.add(checked)

    # ------------------------------------------------------------------ SUMO set-up
    def _write_own_routes(self) -> None:
        lines = ['<routes xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" '
                 'xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/routes_file.xsd">\n',
                 vtype_xml(self.typology.params, self.speed_limit, DEFAULT_STYLE,
                           self.driver_params)]
        for edges, rid in self._sumo_routes.items():
            lines.append(f'    <route id="{rid}" edges="{" ".join(edges)}"/>\n')
        lines.append("</routes>\n")
        self._own_routes.write_text("".join(lines))

    def _output_path(self, kind: str) -> Path:
        assert self.outputs is not None
        return self.outputs / f"{kind}-{max(self.episode, 0):04d}.xml"

    def _args(self, *, outputs: bool = True, seed: int | None = None) -> list[str]:
        routes = ",".join(str(p) for p in [self._own_routes, *self._route_files])
        args = ["--net-file", str(self.net_file), "--route-files", routes,
                "--step-length", f"{self.sumo_step:g}", "--step-method.ballistic", "true",
                "--collision.action", "remove", "--collision.check-junctions", "true",
                "--collision.mingap-factor", "0", "--time-to-teleport", "-1",
                "--no-step-log", "true", "--no-warnings", "true",
                "--duration-log.disable", "true"]
        if self._additional:
            args += ["--additional-files", ",".join(str(p) for p in self._additional)]
        if seed is not None:
            args += ["--seed", str(seed)]
        if outputs and self.outputs is not None:
            self.outputs.mkdir(parents=True, exist_ok=True)
            args += ["--tripinfo-output", str(self._output_path("tripinfo")),
                     "--tripinfo-output.write-unfinished", "true",
                     "--collision-output", str(self._output_path("collisions")),
                     "--device.ssm.probability", "1", "--device.ssm.measures", SSM_MEASURES,
                     "--device.ssm.thresholds", SSM_THRESHOLDS,
                     "--device.ssm.file", str(self._output_path("ssm"))]
        return args + self.sumo_options

    def _load(self, seed: int) -> None:
        """Start SUMO (the first time in this process) or reload it."""
        ls = _libsumo()
        owner = _Process.owner() if _Process.owner is not None else None
        if owner is not None and owner is not self and owner._running:
            raise SumoError(
                "libsumo holds one SUMO simulation per process and another SumoEnv runs it; "
                "close that env first (env.close()) or run this one in another process")
        args = self._args(seed=seed)
        try:
            if ls.simulation.isLoaded():
                ls.load(args)
                _Process.loads += 1
            else:
                ls.start([binary("sumo"), *args])
                _Process.starts += 1
        except ls.TraCIException as err:
            self._running = False
            raise SumoError(f"SUMO could not load {str(self.net_file)!r}: {err}") from None
        _Process.owner = weakref.ref(self)
        self._running = True
        self._styles: set[str] = set()

    def _sumo(self, call: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
        """A libsumo call whose failure is a SumoError naming what SUMO was doing."""
        ls = _libsumo()
        try:
            return call(*args, **kwargs)
        except ls.TraCIException as err:
            what = ", ".join([*map(repr, args), *(f"{k}={v!r}" for k, v in kwargs.items())])
            raise SumoError(f"SUMO failed in {getattr(call, '__name__', 'a call')}({what}) "
                            f"at t={self._now:.1f} s: {err}") from None

    def close(self, *, raise_if_closed: bool = True) -> None:
        """End the simulation (SUMO completes its output files) and free libsumo."""
        if self._running and _Process.owner is not None and _Process.owner() is self:
            ls = _libsumo()
            try:
                ls.close()
            except ls.TraCIException:
                pass
            _Process.owner = None
        self._running = False
        super().close(raise_if_closed=raise_if_closed)

    def __del__(self) -> None:
        try:
            if getattr(self, "_running", False):
                self.close()
        except Exception:  # interpreter shutdown: nothing left to free
            pass

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        """The specs of ``TrafficEnv`` in features mode, for one world."""
        E, dev, g = 1, self.device, self.typology.name
        n = self.n_learner_slots
        shp = (E, n)
        entries: dict[str, Any] = {
            "observation": Unbounded((E, n, num_features(self.neighbours, self.leader_braking)),
                                     dtype=torch.float32, device=dev),
            "mask": Categorical(2, shp, dtype=torch.bool, device=dev),
            "is_init": Categorical(2, (E, n, 1), dtype=torch.bool, device=dev),
            "reward_terms": Composite(
                {t: Unbounded((E, n, 1), device=dev) for t in REWARD_TERMS},
                shape=shp, device=dev),
            "info": Composite(
                {**{k: Unbounded((E, n, 1), device=dev) for k in INFO_VALUES},
                 **{k: Categorical(2, (E, n, 1), dtype=torch.bool, device=dev)
                    for k in INFO_FLAGS}},
                shape=shp, device=dev),
        }
        acts = self.typology.actions
        if self.action_mode == "discrete":
            a_spec: Any = Categorical(len(acts), shp, dtype=torch.int64, device=dev)
        else:
            a_spec = Bounded(min(acts), max(acts), (E, n, 1), dtype=torch.float32, device=dev)
        done: dict[str, Any] = {
            g: Composite({k: Categorical(2, (E, n, 1), dtype=torch.bool, device=dev)
                          for k in ("done", "terminated", "truncated")}, shape=shp, device=dev)}
        for k in ("done", "terminated", "truncated"):
            done[k] = Categorical(2, (E, 1), dtype=torch.bool, device=dev)
        self.observation_spec = Composite({g: Composite(entries, shape=shp, device=dev)},
                                          shape=(E,), device=dev)
        self.action_spec = Composite({g: Composite(action=a_spec, shape=shp, device=dev)},
                                     shape=(E,), device=dev)
        self.reward_spec = Composite(
            {g: Composite(reward=Unbounded((E, n, 1), device=dev), shape=shp, device=dev)},
            shape=(E,), device=dev)
        self.done_spec = Composite(done, shape=(E,), device=dev)

    @property
    def dt(self) -> float:
        return self.config.dt

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            seed = int(torch.empty((), dtype=torch.int64).random_().item())
        self._rng.seed(int(seed))
        self._slot_rng.seed(int(seed) + 1)

    # ------------------------------------------------------------------ demand and styles
    def _draw_style(self) -> Style:
        fixed = self.background_style or {}
        values = []
        for k in ("aggressiveness", "target_speed"):
            lo, hi = DEFAULT_RANGES[k]
            u = self._rng.random()
            values.append(float(fixed[k]) if k in fixed else lo + (hi - lo) * u)
        return Style.of(*values)

    def _style_type(self, style: Style) -> str:
        """The vType of a style, created in the running simulation on first use."""
        tid = style.type_id
        if tid not in self._styles:
            vt = _libsumo().vehicletype
            self._sumo(vt.copy, DRIVER_TYPE, tid)
            attrs = style_attributes(style.aggressiveness, style.target_speed, self.speed_limit)
            vt.setAccel(tid, attrs["accel"])
            vt.setDecel(tid, attrs["decel"])
            vt.setTau(tid, attrs["tau"])
            vt.setMinGap(tid, attrs["minGap"])
            vt.setSpeedFactor(tid, attrs["speedFactor"])
            vt.setImpatience(tid, attrs["impatience"])
            vt.setParameter(tid, "junctionModel.jmTimegapMinor", f"{attrs['jmTimegapMinor']:g}")
            self._styles.add(tid)
        return tid

    def _next_arrival(self, entry: int, after: float) -> float:
        rate = self.arrival_rates[entry]
        if not rate > 0:
            return math.inf
        if math.isinf(rate):
            return after
        return after + self._rng.expovariate(rate)

    def _arrive(self, until: float) -> None:
        """Arrivals before ``until`` (s) join their entry's waiting line, each with its route
        and SUMO-driver style drawn here (the same stream whoever drives)."""
        for e, routes in enumerate(self._entry_routes):
            while self._arrival[e] < until:
                rid = routes[min(int(self._rng.random() * len(routes)), len(routes) - 1)]
                style = self._draw_style()
                if len(self.arrival_log) < ARRIVAL_LOG:
                    self.arrival_log.append((round(self._arrival[e], 6), rid))
                if len(self._waiting[e]) < WAITING_PER_ENTRY:
                    self._waiting[e].append((self._arrival[e], rid, style))
                else:
                    self.lost += 1
                self._arrival[e] = self._next_arrival(e, self._arrival[e])

    def _admit(self, eligible: list[bool]) -> None:
        """The earliest waiting arrivals take random free slots (one per entry whose last
        admitted vehicle SUMO has inserted) and are handed to SUMO, as microtraffic admits."""
        ls = _libsumo()
        heads = sorted((q[0][0], self._slot_rng.random(), e)
                       for e, q in enumerate(self._waiting) if q)
        for _, _, e in heads:
            free = [i for i, ok in enumerate(eligible) if ok]
            if not free:
                return
            if self._pending[e] is not None:
                continue  # its entry is not clear yet: the claim holds
            t, rid, style = self._waiting[e].popleft()
            slot = free[min(int(self._slot_rng.random() * len(free)), len(free) - 1)]
            eligible[slot] = False
            vid = f"v{self._vehicle_count}"
            self._vehicle_count += 1
            learner = slot < self.n_learner_slots
            speed = self.config.spawn_speed
            if learner:
                vtype = LEARNER_TYPE if self.drivers == "learned" else DRIVER_TYPE
            else:
                vtype = self._style_type(style)
                speed = min(speed, style.target_speed)  # SUMO: not above the desired speed
            self._sumo(ls.vehicle.add, vid, rid, typeID=vtype, depart="now",
                       departLane="best", departPos="base", departSpeed=f"{speed:g}")
            self._reserved[vid] = slot
            self._vstyle[vid] = style
            self._pending[e] = vid
            self._entry_of[vid] = e

    # ------------------------------------------------------------------ slots
    def _take(self, vid: str, eligible: list[bool]) -> None:
        """A departed vehicle enters its reserved slot (generated demand) or a free learner
        slot, else a free background slot (SUMO's demand); one that fits no compiled route
        or slot is not observed."""
        ls = _libsumo()
        a = self.state.np
        entry = self._entry_of.pop(vid, None)
        if entry is not None and self._pending[entry] == vid:
            self._pending[entry] = None
        slot = self._reserved.pop(vid, None)
        style = self._vstyle.pop(vid, None)
        edges = list(self._sumo(ls.vehicle.getRoute, vid))
        route = self.routes.match(ls.vehicle.getLaneID(vid), edges,
                                  ls.vehicle.getRouteIndex(vid))
        if slot is None:
            slot = next((i for i, ok in enumerate(eligible) if ok), None)
        if route is None or slot is None:
            self.untracked += 1
            return
        eligible[slot] = False
        self._slot_vid[slot] = vid
        self._vid_slot[vid] = slot
        self._edges[slot] = edges
        a["route"][0, slot] = route
        a["route_end"][0, slot] = self.routes.route_end(route, edges)
        a["active"][0, slot] = True
        a["age"][0, slot] = 0
        a["accel"][0, slot] = 0.0
        a["target_speed"][0, slot] = (style.target_speed if style is not None and
                                      slot >= self.n_learner_slots
                                      else self.typology.params.cruise_speed)
        self._spawned[slot] = True
        if slot < self.n_learner_slots:
            self._style_pending[slot] = True
            if self.drivers == "learned":
                if ls.vehicle.getTypeID(vid) != LEARNER_TYPE:
                    self._sumo(ls.vehicle.setType, vid, LEARNER_TYPE)
                ls.vehicle.setSpeedMode(vid, 0)
                ls.vehicle.setLaneChangeMode(vid, 0)
        if not self._observe(slot, vid):
            self._release(slot)

    def _observe(self, slot: int, vid: str) -> bool:
        """Read a tracked vehicle's position and speed (False: no compiled route holds it)."""
        ls = _libsumo()
        a = self.state.np
        lane = ls.vehicle.getLaneID(vid)
        route = int(a["route"][0, slot])
        if lane not in self.routes.offset[route]:
            edges = self._edges[slot]
            found = self.routes.match(lane, edges, ls.vehicle.getRouteIndex(vid))
            if found is None:
                return False
            route = found
            a["route"][0, slot] = route
            a["route_end"][0, slot] = self.routes.route_end(route, edges)
        a["s"][0, slot] = self.routes.position(route, lane, ls.vehicle.getLanePosition(vid))
        a["v"][0, slot] = ls.vehicle.getSpeed(vid)
        return True

    def _release(self, slot: int) -> None:
        """Free a slot whose new vehicle cannot be placed on a compiled route."""
        vid = self._slot_vid[slot]
        if vid is not None:
            self._vid_slot.pop(vid, None)
        self._slot_vid[slot] = None
        self.state.np["active"][0, slot] = False
        self._spawned[slot] = False
        self.untracked += 1

    # ------------------------------------------------------------------ reset / step
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        if tensordict is not None and "_reset" in tensordict.keys():
            if not bool(tensordict.get("_reset").any()) and self._last is not None:
                return self._last.clone(recurse=False)  # only vehicles asked: the world runs on
        self.episode += 1
        self._load(self._rng.randrange(2**31 - 1))
        st = self.state
        st.clear()
        N = st.N
        self._slot_vid: list[str | None] = [None] * N
        self._vid_slot: dict[str, int] = {}
        self._edges: list[list[str]] = [[] for _ in range(N)]
        self._style_pending = [False] * N
        self._spawned = [False] * N
        self._vstyle: dict[str, Style] = {}
        self._reserved: dict[str, int] = {}  # admitted, not yet inserted: vehicle -> slot
        self._entry_of: dict[str, int] = {}
        self._waiting: list[deque[tuple[float, str, Style]]] = [
            deque() for _ in self._entry_routes]
        self._pending: list[str | None] = [None] * len(self._entry_routes)
        self._vehicle_count = 0
        self.arrival_log: list[tuple[float, str]] = []  # this episode's first arrivals
        self._steps = 0
        self._to_remove: list[str] = []
        self._now = 0.0
        if self.generated_demand:
            self._arrival = [0.0] * len(self.arrival_rates)  # one per entry, as a World
            self._arrive(self.sumo_step)
            self._admit([True] * N)
        departed = self._advance(None, 1)[2]
        eligible = [True] * N
        for vid in departed:
            self._take(vid, eligible)
        st.interaction = st.relate()
        zeros = torch.zeros(1, N)
        false = torch.zeros(1, N, dtype=torch.bool)
        nan = torch.full((1, N), math.nan)
        td = self._output(is_init=self._spawned_mask(), terms={t: zeros for t in REWARD_TERMS},
                          reward=None, terminated=false, truncated=false,
                          flags={k: false for k in INFO_FLAGS},
                          values={"speed": st.v, "travel_time": nan, "entry_gap": nan},
                          root_truncated=torch.zeros(1, 1, dtype=torch.bool),
                          root_terminated=torch.zeros(1, 1, dtype=torch.bool))
        self._last = td
        return td

    def maybe_reset(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Reset only when the root ``done`` is set (a vehicle's end never resets the world)."""
        done = tensordict.get("done", None)
        if done is not None and not bool(done.any()):
            return tensordict
        return super().maybe_reset(tensordict)

    def _spawned_mask(self) -> torch.Tensor:
        out = torch.tensor(self._spawned, dtype=torch.bool)[None]
        self._spawned = [False] * self.state.N
        return out

    def _advance(self, accel: torch.Tensor | None, substeps: int
                 ) -> tuple[set[str], set[str], list[str]]:
        """Run ``substeps`` SUMO steps, steering the learners along ``accel``; return the ids
        that arrived, that collided, and that departed."""
        ls = _libsumo()
        a = self.state.np
        h = self.sumo_step
        arrived: set[str] = set()
        collided: set[str] = set()
        departed: list[str] = []
        steer = []
        v_max = self.typology.params.max_speed
        if accel is not None and self.drivers == "learned":
            acc = accel.tolist()
            for slot in range(self.n_learner_slots):
                vid = self._slot_vid[slot]
                if vid is not None and a["active"][0, slot]:
                    steer.append((vid, float(a["v"][0, slot]), acc[slot]))
        set_speed = ls.vehicle.setSpeed
        for k in range(substeps):
            for vid, v0, acc_k in steer:
                if vid not in arrived and vid not in collided:
                    self._sumo(set_speed, vid, min(max(v0 + acc_k * h * (k + 1), 0.0), v_max))
            self._sumo(ls.simulationStep)
            arrived.update(ls.simulation.getArrivedIDList())
            for c in ls.simulation.getCollisions():
                collided.update((c.collider, c.victim))
            departed += ls.simulation.getDepartedIDList()
        self._now = float(ls.simulation.getTime())
        return arrived - collided, collided, departed

    def _accelerations(self, tensordict: TensorDictBase) -> torch.Tensor:
        g = self.typology.name
        action = tensordict.get((g, "action"))
        if self.action_mode == "discrete":
            return self.action_values[g][action.long().reshape(-1)]
        lo, hi = self.action_values[g].min(), self.action_values[g].max()
        return action.reshape(-1).to(torch.float32).clamp(lo, hi)

    def _read_styles(self, tensordict: TensorDictBase) -> None:
        """Targets (and, for SUMO drivers of the slots, styles) that a transform fed in."""
        g, n, a = self.typology.name, self.n_learner_slots, self.state.np
        target = tensordict.get((g, "target_speed"), None)
        if target is not None:
            given = target.reshape(-1).float().numpy()
            a["target_speed"][0, :n] = given.clip(min=0.1)
        if self.drivers != "sumo":
            return
        aggr = tensordict.get((g, "style", "aggressiveness"), None)
        aggr_values = aggr.reshape(-1).tolist() if aggr is not None else None
        ls = _libsumo()
        for slot in range(n):
            vid = self._slot_vid[slot]
            if vid is None or not self._style_pending[slot]:
                continue
            self._style_pending[slot] = False
            aggressiveness = aggr_values[slot] if aggr_values is not None else DEFAULT_STYLE[0]
            style = Style.of(aggressiveness, float(a["target_speed"][0, slot]))
            self._sumo(ls.vehicle.setType, vid, self._style_type(style))

    def _weights(self, tensordict: TensorDictBase) -> dict[str, float | torch.Tensor]:
        weights: dict[str, float | torch.Tensor] = dict(self.reward_weights)
        g, n = self.typology.name, self.n_learner_slots
        given = tensordict.get((g, "reward_weights"), None)
        if given is not None:
            for term in given.keys():
                if term not in weights:
                    raise ValueError(f"({g!r}, 'reward_weights', {term!r}): unknown reward "
                                     f"term; expected some of {list(REWARD_TERMS)}")
                full = torch.full((1, self.state.N), float(weights[term]))
                full[:, :n] = given.get(term).reshape(1, -1)
                weights[term] = full
        return weights

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        if not self._running:
            raise SumoError("the SUMO simulation is not running: reset the env first")
        ls = _libsumo()
        st, a = self.state, self.state.np
        N, dt = st.N, self.dt
        accel = self._accelerations(tensordict)
        self._read_styles(tensordict)
        # vehicles that ended in the last step leave their slots (timed-out ones leave SUMO)
        if self._to_remove:
            present = set(ls.vehicle.getIDList())
            for vid in self._to_remove:
                if vid in present:
                    self._sumo(ls.vehicle.remove, vid)
            self._to_remove = []
        freed = a["ending"][0].copy()
        for slot in freed.nonzero()[0].tolist():
            vid = self._slot_vid[slot]
            if vid is not None:
                self._vid_slot.pop(vid, None)
            self._slot_vid[slot] = None
        a["active"][0] &= ~freed
        a["ending"][0] = False
        acted = st.active.clone()
        s_prev, v_prev = st.s.clone(), st.v.clone()
        self._steps += 1
        if self.generated_demand:
            self._arrive(self._now + dt)
            reserved = set(self._reserved.values())
            self._admit([not a["active"][0, i] and not freed[i] and i not in reserved
                         for i in range(N)])
        arrived_ids, collided_ids, departed = self._advance(accel, self.substeps)
        present = set(ls.vehicle.getIDList())
        arrived = torch.zeros(1, N, dtype=torch.bool)
        crashed = torch.zeros(1, N, dtype=torch.bool)
        lost = torch.zeros(1, N, dtype=torch.bool)
        v_max = self.typology.params.max_speed
        acc = accel.tolist()
        for slot in acted[0].nonzero()[:, 0].tolist():
            vid = self._slot_vid[slot]
            assert vid is not None
            if vid in collided_ids:
                crashed[0, slot] = True
            elif vid in arrived_ids:
                arrived[0, slot] = True
            elif vid in present and self._observe(slot, vid):
                continue
            else:
                lost[0, slot] = True
            # gone within the step: its state of the step's start, carried on at its speed
            v0 = float(v_prev[0, slot])
            v1 = v0
            if slot < self.n_learner_slots and self.drivers == "learned":
                v1 = min(max(v0 + acc[slot] * dt, 0.0), v_max)
            s1 = float(s_prev[0, slot]) + 0.5 * (v0 + v1) * dt
            if arrived[0, slot]:
                s1 = max(s1, float(a["route_end"][0, slot]))
            a["s"][0, slot], a["v"][0, slot] = s1, v1
        st.assign("accel", torch.where(acted, (st.v - v_prev) / dt, torch.zeros_like(st.v)))
        a["age"][0] += acted[0].numpy()
        timed_out = (acted & (st.age >= st.max_vehicle_steps) & ~crashed & ~arrived) | lost
        st.assign("ending", crashed | arrived | timed_out)
        for slot in timed_out[0].nonzero()[:, 0].tolist():
            vid = self._slot_vid[slot]
            if vid is not None and vid in present:
                self._to_remove.append(vid)
        travel = torch.where(st.ending, st.age.float() * dt, torch.full_like(st.s, math.nan))
        # new vehicles take the slots that were empty before this step
        reserved = set(self._reserved.values())
        eligible = [not a["active"][0, i] and not freed[i] and i not in reserved
                    for i in range(N)]
        for vid in departed:
            if vid in present and vid not in self._vid_slot:
                self._take(vid, eligible)
        spawned = self._spawned_mask()
        st.interaction = it = st.relate()
        danger, violation, standing, entry_gap = events(
            it, st.s, s_prev, st.v, acted, self.config.danger_time, self.config.violation_brake)
        out = StepOutput(acted=acted, is_init=spawned, arrived=arrived, crashed=crashed,
                         timed_out=timed_out, danger=danger, yield_violation=violation,
                         standing=standing, travel_time=travel, entry_gap=entry_gap)
        needed = braking_to_leader(st.v, it.leader_gap, it.leader_speed)
        terms = reward_terms(out, st.v, st.target_speed, needed, self.config.danger_time)
        reward = combine(terms, self._weights(tensordict))
        root_trunc = torch.zeros(1, 1, dtype=torch.bool)
        root_term = torch.zeros(1, 1, dtype=torch.bool)
        truncated = timed_out
        if self.max_steps is not None and self._steps >= self.max_steps:
            root_trunc[:] = True
            truncated = truncated | (st.active & ~st.ending)
        elif not self.generated_demand and ls.simulation.getMinExpectedNumber() == 0:
            root_term[:] = True  # SUMO's demand is spent and the network is empty
        td = self._output(is_init=spawned, terms=terms, reward=reward,
                          terminated=arrived | crashed, truncated=truncated,
                          flags={"arrived": arrived, "crashed": crashed, "timed_out": timed_out},
                          values={"speed": st.v, "travel_time": travel,
                                  "entry_gap": entry_gap},
                          root_truncated=root_trunc, root_terminated=root_term)
        self._last = td.exclude((self.typology.name, "reward"))
        return td

    def _output(self, *, is_init: torch.Tensor, terms: Mapping[str, torch.Tensor],
                reward: torch.Tensor | None, terminated: torch.Tensor, truncated: torch.Tensor,
                flags: Mapping[str, torch.Tensor], values: Mapping[str, torch.Tensor],
                root_truncated: torch.Tensor, root_terminated: torch.Tensor) -> TensorDictBase:
        """The env's output, entry for entry as ``TrafficEnv``'s (fresh tensors only: the
        state's tensors are views the next step overwrites)."""
        st = self.state
        present, valid = st.active.clone(), st.alive()
        obs = features(st.as_world(), self.neighbours, leader_braking=self.leader_braking)
        g, sl = self.typology.name, self.group_slices[self.typology.name]
        m = valid[:, sl]
        m1 = present[:, sl, None]

        def col(x: torch.Tensor) -> torch.Tensor:
            x = x[:, sl, None]
            return torch.where(m1, x, torch.zeros_like(x))

        group: dict[str, Any] = {
            "observation": obs[:, sl],
            "mask": m,
            "is_init": is_init[:, sl, None],
            "done": (terminated | truncated)[:, sl, None],
            "terminated": terminated[:, sl, None].clone(),
            "truncated": truncated[:, sl, None].clone(),
            "reward_terms": TensorDict({t: col(terms[t]) for t in REWARD_TERMS},
                                       batch_size=m.shape),
            "info": TensorDict({**{k: flags[k][:, sl, None].clone() for k in INFO_FLAGS},
                                "speed": col(values["speed"]),
                                "travel_time": values["travel_time"][:, sl, None].clone(),
                                "entry_gap": values["entry_gap"][:, sl, None].clone()},
                               batch_size=m.shape),
        }
        if reward is not None:
            group["reward"] = col(reward.float())
        return TensorDict({g: TensorDict(group, batch_size=m.shape),
                           "done": root_truncated | root_terminated,
                           "terminated": root_terminated.clone(),
                           "truncated": root_truncated.clone()}, batch_size=[1])

    # ------------------------------------------------------------------ helpers
    def output_files(self) -> dict[str, list[Path]]:
        """SUMO's output files so far, by kind (an episode's are complete once the env is
        reset or closed)."""
        if self.outputs is None:
            return {k: [] for k in OUTPUT_KINDS}
        return {k: sorted(self.outputs.glob(f"{k}-*.xml")) for k in OUTPUT_KINDS}


def _arm(edge: str) -> str | None:
    m = re.fullmatch(r"(?:in|out)(\d+)", edge)
    return m.group(1) if m else None


def no_uturn(edges: list[str]) -> bool:
    """The roundabout twin's routes that do not leave by the arm they came in on."""
    return _arm(edges[0]) is None or _arm(edges[0]) != _arm(edges[-1])


def make_sumo_roundabout(
    num_envs: int = 1,
    typologies: Mapping[str, int] | None = None,
    obs_mode: str = "features",
    arms: int = 3,
    radius: float = 15.0,
    arm_length: float = 40.0,
    lane_width: float = 3.5,
    **kwargs: Any,
) -> SumoEnv:
    """The built-in roundabout's twin in SUMO (default: three arms, ring radius 15 m, 40 m
    arms, 8 cars), generated with netconvert from plain node/edge XML
    (:mod:`microtraffic_sumo.netgen`); no U-turns; diverge zones dropped as the built-in's
    are (its exits split within 5 m; SUMO's smooth junction curves take longer)."""
    net = netgen.roundabout_net(arms, float(radius), float(arm_length), float(lane_width))
    kwargs.setdefault("diverge_zones", False)
    kwargs.setdefault("speed_limit", netgen.EDGE_SPEED)
    return SumoEnv(net, num_envs=num_envs, typologies=typologies, obs_mode=obs_mode,
                   route_filter=no_uturn, route_filter_key="no_uturn", **kwargs)


def make_sumo(
    net_file: str | os.PathLike[str] | None = None,
    route_files: Sequence[str | os.PathLike[str]] | str | None = None,
    num_envs: int = 1,
    typologies: Mapping[str, int] | None = None,
    obs_mode: str = "features",
    **kwargs: Any,
) -> SumoEnv:
    """Any SUMO network (``net_file``) with SUMO's demand (``route_files``) or, without
    them, the env's generated demand at every entry (``density`` or ``demand``)."""
    if net_file is None:
        raise ValueError("make('sumo') needs net_file=PATH of a SUMO .net.xml")
    if isinstance(route_files, (str, os.PathLike)):
        route_files = [route_files]
    return SumoEnv(net_file, route_files=route_files, num_envs=num_envs, typologies=typologies,
                   obs_mode=obs_mode, **kwargs)


make_sumo_roundabout.accepted_kwargs = tuple(  # type: ignore[attr-defined]
    k for k in plugins.forwarded_kwargs(make_sumo_roundabout, SumoEnv, WorldConfig)
    if k not in ("route_filter", "route_filter_key"))
make_sumo.accepted_kwargs = plugins.forwarded_kwargs(  # type: ignore[attr-defined]
    make_sumo, SumoEnv, WorldConfig)
# `microtraffic evaluate --env-name sumo-roundabout` and sweeps: SUMO's own drivers in the
# learner slots are the baseline column (microtraffic.eval.sweep.baseline_drivers)
make_sumo_roundabout.baseline_drivers = ("sumo", {"drivers": "sumo"})  # type: ignore[attr-defined]
make_sumo.baseline_drivers = ("sumo", {"drivers": "sumo"})  # type: ignore[attr-defined]
