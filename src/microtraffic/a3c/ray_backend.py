"""The Ray backend: A3C workers as Ray actors, the global nets on a parameter-server actor.

The same worker loop runs on every backend (:func:`microtraffic.a3c.worker.run_segments`); on
this one its :class:`~microtraffic.a3c.links.GlobalLink` is a :class:`ParameterServerLink`:

* :class:`ParameterServer` (one actor per run) holds each group's global nets and optimiser
  and the frame and update counters. Ray runs an actor's calls one at a time, so a push (local
  gradients in, one optimiser step per group, the new weights out) is atomic, as the local
  backend's lock makes it: Algorithm 5's per-group learners, asynchronous, with no barrier
  between workers.
* :class:`RayWorker` actors run the worker loop; their messages (progress, the final
  ``Finished``/``Failed``) reach the parent through a Ray queue. A worker actor that dies is
  restarted by Ray and its loop starts again from the global weights (the parent logs it).
* The parent (:class:`RayBackend`, driven by :class:`~microtraffic.a3c.trainer.A3C` exactly as
  the local backend is) copies the server's state into its own global nets to checkpoint, so
  Ray and local checkpoints are one format. If the server dies, the run ends with a clear
  error and the last checkpoint stays as it was.

What Ray lacks and this module adds is only the gradient push: Ray (like TorchRL's
``RayCollector``) moves data and weights, not gradients. Ray is the optional extra
``microtraffic[ray]``.
"""

from __future__ import annotations

import contextlib
import os
import socket
import sys
import time
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

import torch
from tensordict import TensorDict

from microtraffic.a3c.config import A3CConfig
from microtraffic.a3c.messages import Message, Progress
from microtraffic.a3c.sync import ActorCritic, as_learner_nets
from microtraffic.optim import make_shared_optimizer, set_lr

if TYPE_CHECKING:
    from microtraffic.a3c.trainer import A3C
    from microtraffic.a3c.worker import _Learner

__all__ = ["ParameterServer", "ParameterServerLink", "RayBackend", "RayWorker", "ray_available"]

WORKER_RESTARTS = 3  # times Ray restarts a worker actor that died
SERVER_POLL = 30.0  # s between notes while a parameter-server call is unanswered
SERVER_PATIENCE = 600.0  # s of silence after which the server counts as gone
FRAME_SYNC = 0.5  # s at most between a worker's frame reports when it does not push

PackedGrads = tuple[torch.Tensor, tuple[bool, ...]]


class FlatTensors:
    """A module's tensors moved as one contiguous buffer per dtype.

    Pickling a tensordict or a list of small tensors costs Ray milliseconds per push (the
    tensors' metadata, not their bytes); one flat tensor per dtype costs a tenth of that.
    ``pack`` reads the tensors into the buffers, ``unpack_into`` writes buffers back in place.
    """

    def __init__(self, tensors: list[torch.Tensor]) -> None:
        dtypes = sorted({t.dtype for t in tensors}, key=str)
        self.groups = [[t for t in tensors if t.dtype == d] for d in dtypes]

    def pack(self) -> list[torch.Tensor]:
        return [_flat(group) for group in self.groups]

    def unpack_into(self, packed: list[torch.Tensor]) -> None:
        for group, flat in zip(self.groups, packed, strict=True):
            for t, part in zip(group, _split(flat, group), strict=True):
                t.copy_(part)


def _leaves(module: torch.nn.Module) -> list[torch.Tensor]:
    """The module's parameters and buffers, in the order ``TensorDict.from_module`` gives."""
    return list(TensorDict.from_module(module).data.values(True, True))


def _flat(tensors: list[torch.Tensor]) -> torch.Tensor:
    return torch.cat([t.detach().reshape(-1) for t in tensors]) if tensors else torch.empty(0)


def _split(flat: torch.Tensor, like: list[torch.Tensor]) -> list[torch.Tensor]:
    parts = torch.split(flat, [t.numel() for t in like])
    return [part.view_as(t).to(t.dtype) for part, t in zip(parts, like, strict=True)]


def pack_grads(params: list[torch.nn.Parameter]) -> PackedGrads:
    """The parameters' gradients as one tensor, and which of them had one."""
    present = tuple(p.grad is not None for p in params)
    return _flat([p.grad for p in params if p.grad is not None]), present


def unpack_grads(packed: PackedGrads,
                 params: list[torch.nn.Parameter]) -> list[torch.Tensor | None]:
    """:func:`pack_grads` undone: one gradient (or ``None``) per parameter."""
    flat, present = packed
    if len(present) != len(params):
        raise ValueError(f"gradients for {len(present)} parameters, the net has {len(params)}")
    with_grad = [p for p, has in zip(params, present, strict=True) if has]
    grads = iter(_split(flat, with_grad))
    return [next(grads) if has else None for has in present]


def ray_available() -> bool:
    import importlib.util

    return importlib.util.find_spec("ray") is not None


@contextlib.contextmanager
def _environ(**values: str) -> Iterator[None]:
    """``os.environ`` with ``values`` set, restored afterwards."""
    saved = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _ray() -> Any:
    try:
        import ray
    except ImportError:
        raise ValueError("backend='ray' needs Ray: pip install 'microtraffic[ray]'") from None
    return ray


class _ServerState:
    """The parameter server's state (a plain class, wrapped by ``ray.remote`` below)."""

    def __init__(self, env_factory: Any, nets_factory: Any, config: A3CConfig,
                 state: dict[str, Any]) -> None:
        torch.set_num_threads(1)
        env = env_factory()
        try:
            nets = as_learner_nets(nets_factory(env))
        finally:
            env.close()
        self.nets = {k: ActorCritic(a, c) for k, (a, c) in nets.items()}
        # one process owns these statistics, so the multi-tensor kernels are safe (and
        # faster than the per-tensor ones shared memory needs)
        kwargs = {"foreach": True, **config.optimizer_kwargs}
        self.optimizers = {k: make_shared_optimizer(config.optimizer, net.parameters(),
                                                    config.lr, **kwargs)
                           for k, net in self.nets.items()}
        for k, net in self.nets.items():
            net.load_state_dict(state["nets"][k])
            self.optimizers[k].load_state_dict(state["optimizers"][k])
        self.frames, self.updates = int(state["frames"]), int(state["updates"])
        self.stop = False
        self.starts: dict[int, int] = {}
        self._packed_weights = {k: FlatTensors(_leaves(net)) for k, net in self.nets.items()}

    def push(self, grads: dict[str, PackedGrads], frames: int,
             lr: float) -> tuple[dict[str, list[torch.Tensor]], int, bool]:
        """One optimiser step per group with the worker's gradients at learning rate ``lr``,
        and its frames counted; the new weights, the frame total and whether to stop, back in
        the same reply."""
        for k, packed in grads.items():
            params = list(self.nets[k].parameters())
            for p, g in zip(params, unpack_grads(packed, params), strict=True):
                p.grad = g
            set_lr(self.optimizers[k], lr)
            self.optimizers[k].step()
        self.updates += 1
        self.frames += frames
        return {k: self._packed_weights[k].pack() for k in grads}, self.frames, self.stop

    def weights(self) -> dict[str, list[torch.Tensor]]:
        return {k: flat.pack() for k, flat in self._packed_weights.items()}

    def add_frames(self, n: int) -> tuple[int, bool]:
        self.frames += n
        return self.frames, self.stop

    def request_stop(self) -> None:
        self.stop = True

    def stopping(self) -> bool:
        return self.stop

    def started(self, rank: int) -> int:
        """A worker (re)started its loop; returns how many times it has."""
        self.starts[rank] = self.starts.get(rank, 0) + 1
        return self.starts[rank]

    def counters(self) -> tuple[int, int, dict[int, int]]:
        return self.frames, self.updates, dict(self.starts)

    def state(self) -> dict[str, Any]:
        return {"nets": {k: net.state_dict() for k, net in self.nets.items()},
                "optimizers": {k: opt.state_dict() for k, opt in self.optimizers.items()},
                "frames": self.frames, "updates": self.updates}


class ParameterServerLink:
    """A worker's link to the parameter server (see :class:`~microtraffic.a3c.links.GlobalLink`)."""

    def __init__(self, server: Any, queue: Any) -> None:
        self.server, self.queue = server, queue
        self._weights: dict[str, list[torch.Tensor]] = {}
        self._targets: dict[str, FlatTensors] = {}
        self._stop = False
        self._frames = 0  # the run's total at the last reply
        self._unsent = 0  # frames collected here since then
        self._last_reply = time.monotonic()
        self._pushed = True  # since the last frame count

    def attach(self, learners: dict[str, _Learner]) -> None:
        ray = _ray()
        self._targets = {k: FlatTensors(_leaves(lr.local)) for k, lr in learners.items()}
        self._weights = ray.get(self.server.weights.remote())
        self._frames, self._stop = ray.get(self.server.add_frames.remote(0))  # a resumed total

    def pull(self, learner: _Learner) -> None:
        self._targets[learner.name].unpack_into(self._weights[learner.name])

    def push(self, ready: list[_Learner], lr: float) -> None:
        ray = _ray()
        grads = {learner.name: pack_grads(learner.params) for learner in ready}
        weights, self._frames, self._stop = ray.get(
            self.server.push.remote(grads, self._unsent, lr))
        self._unsent = 0
        self._last_reply = time.monotonic()
        self._pushed = True
        self._weights.update(weights)

    def count_frames(self, n: int) -> int:
        """The frames travel with the next push (one round trip per segment, not two); the
        server is asked on its own only after a segment without a push, at most every
        ``FRAME_SYNC`` s (Delayed A3C), so the budget and the stop flag stay fresh there too."""
        self._unsent += n
        idle = not self._pushed and time.monotonic() - self._last_reply >= FRAME_SYNC
        self._pushed = False
        if idle:
            self._frames, self._stop = _ray().get(self.server.add_frames.remote(self._unsent))
            self._unsent = 0
            self._last_reply = time.monotonic()
        return self._frames + self._unsent

    def send(self, message: Message) -> None:
        self.queue.put(message)

    def stopping(self) -> bool:
        return self._stop


class _WorkerActor:
    """One worker actor (a plain class, wrapped by ``ray.remote`` below)."""

    def run(self, rank: int, env_factory: Any, nets_factory: Any, config: A3CConfig,
            server: Any, queue: Any) -> str:
        from microtraffic.a3c.worker import run_segments

        ray = _ray()
        starts = ray.get(server.started.remote(rank))
        node = ray.get_runtime_context().get_node_id()
        queue.put(Progress(rank, note=f"worker {rank} started on node {node[:8]} "
                                      f"(host {socket.gethostname()}, pid {os.getpid()}, "
                                      f"start {starts})"))
        try:
            run_segments(rank, env_factory, nets_factory, config,
                         ParameterServerLink(server, queue))
        except SystemExit:
            pass  # the Failed message is sent; the parent raises
        return node


def _remote_classes() -> tuple[Any, Any]:
    ray = _ray()
    server = ray.remote(num_cpus=0)(_ServerState)
    worker = ray.remote(num_cpus=1, max_restarts=WORKER_RESTARTS,
                        max_task_retries=WORKER_RESTARTS)(_WorkerActor)
    return server, worker


ParameterServer = _ServerState  # the actor's class, for readers and type checkers
RayWorker = _WorkerActor


class RayBackend:
    """The parent side of a Ray run (the same methods as :class:`~.local.LocalBackend`)."""

    def __init__(self, trainer: A3C) -> None:
        self.trainer = trainer
        self.config = trainer.config
        self.errors: list[str] = []
        self._started_ray = False
        self.server: Any = None
        self.queue: Any = None
        self.workers: list[Any] = []
        self.runs: list[Any] = []
        self.nodes: dict[int, str] = {}
        self._counters = (trainer.frames, trainer.updates)
        self._starts: dict[int, int] = {}

    def start(self) -> None:
        ray = _ray()
        from ray.util.queue import Queue

        if not ray.is_initialized():
            address = self.config.ray_address
            # the factories' modules must import on the workers: this process's path travels
            # with the job (on other machines, install the packages there or use py_modules)
            path = os.pathsep.join(p for p in sys.path if p)
            if address is None:
                # a cluster of our own inherits the path from this process, so its pre-started
                # worker processes serve the actors (a runtime_env would start new ones)
                with _environ(PYTHONPATH=path):
                    ray.init(include_dashboard=False, log_to_driver=False,
                             num_cpus=max(self.config.num_workers, 1))
            else:
                ray.init(address=address, log_to_driver=False,
                         runtime_env={"env_vars": {"PYTHONPATH": path}})
            self._started_ray = True
        server_cls, worker_cls = _remote_classes()
        t = self.trainer
        state = {"nets": {k: n.state_dict() for k, n in t.global_nets.items()},
                 "optimizers": {k: o.state_dict() for k, o in t.optimizers.items()},
                 "frames": t.frames, "updates": t.updates}
        self.server = server_cls.remote(t.env_factory, t.nets_factory, self.config, state)
        self.queue = Queue()
        self.workers = [worker_cls.options(scheduling_strategy="SPREAD").remote()
                        for _ in range(self.config.num_workers)]
        self.runs = [w.run.remote(r, t.env_factory, t.nets_factory, self.config, self.server,
                                  self.queue) for r, w in enumerate(self.workers)]

    def receive(self, timeout: float) -> Message | None:
        from ray.util.queue import Empty

        try:
            msg = self.queue.get(timeout=timeout)
        except Empty:
            return None
        note = getattr(msg, "note", None)
        if note:
            sys.stderr.write(note + "\n")
        return msg

    def _server_call(self, method: str, *args: Any) -> Any:
        """A call to the server; a slow answer (a loaded machine) is waited for, with a note,
        up to ``SERVER_PATIENCE`` s; only a dead actor (or that silence) ends the run."""
        ray = _ray()
        ref = getattr(self.server, method).remote(*args)
        waited = 0.0
        while True:
            try:
                return ray.get(ref, timeout=SERVER_POLL)
            except ray.exceptions.GetTimeoutError:
                waited += SERVER_POLL
                if waited >= SERVER_PATIENCE:
                    raise RuntimeError(f"the parameter server did not answer {method!r} for "
                                       f"{waited:.0f} s; the last checkpoint was kept as it "
                                       "was") from None
                sys.stderr.write(f"the parameter server has not answered {method!r} for "
                                 f"{waited:.0f} s; waiting\n")
            except ray.exceptions.RayActorError as err:
                cause = " ".join(str(err).split())[:300]
                raise RuntimeError(f"the parameter server is gone ({type(err).__name__}: "
                                   f"{cause}); the last checkpoint was kept as it was") from None

    def counters(self) -> tuple[int, int]:
        if self.server is None:
            return self._counters
        frames, updates, starts = self._server_call("counters")
        for rank, n in starts.items():
            if n > self._starts.get(rank, 1):
                sys.stderr.write(f"worker {rank} was restarted by Ray (start {n})\n")
        self._starts = starts
        self._counters = (frames, updates)
        return self._counters

    def request_stop(self) -> None:
        if self.server is not None:
            with contextlib.suppress(Exception):
                self._server_call("request_stop")

    @contextlib.contextmanager
    def snapshot(self) -> Iterator[None]:
        """The server's state copied into the parent's global nets and optimisers."""
        if self.server is not None:
            state = self._server_call("state")
            t = self.trainer
            for k, net in t.global_nets.items():
                net.load_state_dict(state["nets"][k])
                t.optimizers[k].load_state_dict(state["optimizers"][k])
            self._counters = (state["frames"], state["updates"])
        yield

    def silent_deaths(self, finished: set[int], receive: Any) -> list[str]:
        """A worker's loop that ended without its final message, after Ray gave up on it."""
        ray = _ray()
        done, _ = ray.wait(self.runs, num_returns=len(self.runs), timeout=0)
        errors = []
        for ref in done:
            rank = self.runs.index(ref)
            if rank in finished:
                continue
            try:
                self.nodes[rank] = ray.get(ref)
            except Exception as err:  # the actor died more often than Ray restarts it
                receive(self.receive(0.5))
                if rank not in finished:
                    errors.append(f"worker {rank} died and was not restarted: "
                                  f"{type(err).__name__}: {str(err).splitlines()[0]}")
        return errors

    def shutdown(self, receive: Any) -> None:
        ray = _ray()
        deadline = time.monotonic() + 30
        pending = list(self.runs)
        while pending and time.monotonic() < deadline:
            receive(self.receive(0.05))
            done, pending = ray.wait(pending, num_returns=len(pending), timeout=0)
        while (msg := self.receive(0.05)) is not None:
            receive(msg)
        for ref, rank in zip(self.runs, range(len(self.runs))):
            with contextlib.suppress(Exception):
                self.nodes.setdefault(rank, ray.get(ref, timeout=0))
        try:
            self.counters()  # a restart after the watch loop's last poll is still reported
            with self.snapshot():
                pass
        except RuntimeError as err:
            self.errors.append(str(err))
        for actor in [*self.workers, self.server]:
            with contextlib.suppress(Exception):
                ray.kill(actor)
        self.server = None
        if self._started_ray:
            ray.shutdown()
