"""Learned microtraffic drivers inside Eclipse SUMO, added through entry points only.

Two env plugins (``microtraffic.envs``): ``sumo-roundabout``, the SUMO twin of microtraffic's
roundabout, and ``sumo``, any SUMO network with SUMO's or a generated demand. Both have the
keys and specs of microtraffic's roundabout in features mode, so a model trained in
microtraffic drives in SUMO unchanged; :func:`evaluate` writes microtraffic's report with
SUMO's drivers as the baseline and SUMO's own measurements (tripinfo, collisions, SSM).
"""

from __future__ import annotations

from microtraffic_sumo.env import SumoEnv, make_sumo, make_sumo_roundabout, process_counts
from microtraffic_sumo.evaluate import evaluate
from microtraffic_sumo.outputs import summarise
from microtraffic_sumo.tools import SumoError
from microtraffic_sumo.vtypes import style_attributes

__all__ = ["SumoEnv", "SumoError", "evaluate", "make_sumo", "make_sumo_roundabout",
           "process_counts", "style_attributes", "summarise"]
