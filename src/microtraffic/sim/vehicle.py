"""Physical parameters of a vehicle class: the type that agent typologies fill in."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class VehicleParams:
    """Footprint and longitudinal limits of one vehicle class (SI units: m, m/s, m/s^2).

    ``max_brake`` is the physical limit that the integrator enforces (background IDM drivers may
    use it in emergencies); learners are further limited by their action set. ``cruise_speed`` is
    the default target of the speed reward term and of the IDM driver.
    """

    length: float = 4.5
    width: float = 1.8
    max_speed: float = 14.0
    max_accel: float = 3.0
    max_brake: float = 6.0
    cruise_speed: float = 8.0

    def __post_init__(self) -> None:
        for name in ("length", "width", "max_speed", "max_accel", "max_brake", "cruise_speed"):
            value = getattr(self, name)
            if not value > 0:
                raise ValueError(f"VehicleParams.{name} must be > 0, got {value!r}")
        if self.cruise_speed > self.max_speed:
            raise ValueError(
                f"VehicleParams.cruise_speed ({self.cruise_speed}) must not exceed "
                f"max_speed ({self.max_speed})"
            )
