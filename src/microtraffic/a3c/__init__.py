"""Asynchronous advantage actor-critic: the orchestrator, its workers, and checkpoints."""

from microtraffic.a3c.checkpoint import export_policy, load_checkpoint, save_checkpoint
from microtraffic.a3c.config import A3CConfig
from microtraffic.a3c.sync import ActorCritic, WeightCopier, push_gradients
from microtraffic.a3c.trainer import A3C, TrainResult, WorkerError
from microtraffic.a3c.worker import NonFiniteUpdates

__all__ = [
    "A3C",
    "A3CConfig",
    "ActorCritic",
    "NonFiniteUpdates",
    "TrainResult",
    "WeightCopier",
    "WorkerError",
    "export_policy",
    "load_checkpoint",
    "push_gradients",
    "save_checkpoint",
]
