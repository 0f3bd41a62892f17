"""Driving styles as SUMO vehicle types, so SUMO's drivers can be swept like learned ones.

A style ``(aggressiveness a in [0, 1], target_speed in m/s)`` maps onto the vType attributes
of SUMO's Krauss driver and junction model. The car-following part is the one
:meth:`microtraffic.agents.IDMParams.from_style` uses for microtraffic's IDM baseline:

============== =============================== ==========================================
attribute      value                           why
============== =============================== ==========================================
accel          1.0 + 1.0 a  (m/s^2)             harder acceleration when aggressive
decel          2.0 + 1.0 a  (m/s^2)             comfortable braking
tau            max(0.5, 1.5 - 0.8 a)  (s)       shorter time headway
minGap         max(0.5, 2.0 - 1.2 a)  (m)       standstill gap
speedFactor    target_speed / lane speed        desired speed = the target on the edges
jmTimegapMinor max(0.5, 2.0 - 1.5 a)  (s)       gap kept before a priority vehicle
impatience     0.5 a                            readiness to make priority cars brake
============== =============================== ==========================================

``speedDev`` is 0 so the desired speed is the target itself, and ``sigma`` (Krauss's random
dawdling) is 0, as microtraffic's drivers are deterministic: with SUMO's default 0.5 the
learned drivers, who never met a leader slowing down at random, ran into SUMO drivers two to
three times as often (``driver_params={"sigma": 0.5}`` restores it). The rest (the Krauss
model, emergencyDecel 6 m/s^2 = the car's max brake) is SUMO's default or the car's.
Styles are rounded to a grid (0.05 in aggressiveness, 0.1 m/s in speed) and each grid point is
one vType, created once per simulation.
"""

from __future__ import annotations

from dataclasses import dataclass

from microtraffic.sim.vehicle import VehicleParams

__all__ = ["DRIVER_TYPE", "LEARNER_TYPE", "Style", "style_attributes", "vtype_xml"]

DRIVER_TYPE = "mt_car"  # SUMO drivers (the base of every style type)
LEARNER_TYPE = "mt_learner"  # vehicles under external control
AGGR_STEP, SPEED_STEP = 0.05, 0.1
DRIVER_DEFAULTS = {"sigma": "0"}  # SUMO drivers' vType attributes besides the style's


@dataclass(frozen=True)
class Style:
    """A driving style on the vType grid."""

    aggressiveness: float
    target_speed: float

    @classmethod
    def of(cls, aggressiveness: float, target_speed: float) -> Style:
        a = round(min(max(float(aggressiveness), 0.0), 1.0) / AGGR_STEP) * AGGR_STEP
        v = max(SPEED_STEP, round(float(target_speed) / SPEED_STEP) * SPEED_STEP)
        return cls(round(a, 4), round(v, 4))

    @property
    def type_id(self) -> str:
        return f"{DRIVER_TYPE}_a{self.aggressiveness:.2f}_v{self.target_speed:.1f}"


def style_attributes(aggressiveness: float, target_speed: float,
                     speed_limit: float) -> dict[str, float]:
    """SUMO vType attributes of a style (see the module docstring); ``speed_limit`` is the
    lane speed the target is relative to."""
    a = min(max(float(aggressiveness), 0.0), 1.0)
    return {
        "accel": 1.0 + 1.0 * a,
        "decel": 2.0 + 1.0 * a,
        "tau": max(0.5, 1.5 - 0.8 * a),
        "minGap": max(0.5, 2.0 - 1.2 * a),
        "speedFactor": float(target_speed) / float(speed_limit),
        "jmTimegapMinor": max(0.5, 2.0 - 1.5 * a),
        "impatience": 0.5 * a,
    }


def vtype_xml(params: VehicleParams, speed_limit: float, style: tuple[float, float],
              extra: dict[str, str] | None = None) -> str:
    """The two base vTypes: SUMO drivers (of ``style``) and learners (same body)."""
    body = (f'length="{params.length}" width="{params.width}" maxSpeed="{params.max_speed}" '
            f'emergencyDecel="{params.max_brake}" speedDev="0"')
    attrs = style_attributes(*style, speed_limit)
    driver = " ".join(f'{k}="{v:.4g}"' for k, v in attrs.items())
    more = " ".join(f'{k}="{v}"' for k, v in {**DRIVER_DEFAULTS, **(extra or {})}.items())
    return (f'    <vType id="{DRIVER_TYPE}" {body} {driver} {more} color="0.9,0.8,0.2"/>\n'
            f'    <vType id="{LEARNER_TYPE}" {body} accel="{params.max_accel}" '
            f'decel="{params.max_brake}" color="0.2,0.45,0.9"/>\n')
