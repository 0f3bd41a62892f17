"""Vehicle typologies and the rule-based drivers used as background traffic and baselines."""

from __future__ import annotations

from microtraffic.agents.idm import IDMParams, IDMPolicy, discretise, idm_accel
from microtraffic.agents.typologies import CAR, Typology

__all__ = ["CAR", "IDMParams", "IDMPolicy", "Typology", "discretise", "idm_accel"]
