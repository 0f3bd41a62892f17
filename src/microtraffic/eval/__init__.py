"""Evaluation: returns of a policy, metrics, style sweeps, rendering."""

from microtraffic.eval.metrics import TrafficMetrics, traffic_metrics
from microtraffic.eval.returns import ReturnStats, evaluate_returns

__all__ = ["ReturnStats", "TrafficMetrics", "evaluate_returns", "traffic_metrics"]
