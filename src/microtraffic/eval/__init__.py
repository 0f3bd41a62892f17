"""Evaluation: returns of a policy, metrics, style sweeps, rendering."""

from microtraffic.eval.returns import ReturnStats, evaluate_returns

__all__ = ["ReturnStats", "evaluate_returns"]
