"""What a real drive adds to the PME1R joint: friction, backlash, cogging, a transport delay, limits.

Each effect is one knob of :class:`NonIdealConfig` (``nonideal:`` in the emulator YAML); all off by
default, and then :func:`make_physics` returns the exact :class:`sim.pme1r.PME1RPhysics`, so the
paper's plant (58) and the demo are unchanged. With any knob on, :class:`NonIdealPhysics` adds, on
the motor side::

    F(omega) = [F_c + (F_s - F_c) exp(-(omega / omega_s)^2)] tanh(omega / omega_c)   (Stribeck)
        F_c, F_s: the positive-direction levels for omega > 0, the negative ones for omega < 0
    tau_cog = A sin(p theta_m)                      (cogging: p periods per motor revolution)
    tau_link = k dz(theta_m / N - theta_l, g / 2) + c (omega_m / N - omega_l) [in contact]
        dz: the dead zone of a backlash gap g rad (load side)
    tau_m = clip(K clip(u, +-V_sat) + K u_0, +-T_sat)   (amplifier and current limits)

and :class:`TransportDelay` holds each feedback sample back by whole sample periods. With
``encoder_direction: -1`` the encoder counts against the motor's torque (a reversed encoder or
motor phase order): the drive reports minus the shaft's angle and velocity, so the rigid model the
host sees is ``(-b, d, -q)`` and friction keeps its level.
Coulomb friction of level F_c Nm shifts x2' by -F_c / J sign(omega): ``friction_level`` is that, rad/s^2.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from sim.pme1r import PME1RParams, PME1RPhysics

__all__ = ["NonIdealConfig", "NonIdealPhysics", "TransportDelay", "make_physics"]


class NonIdealConfig(BaseModel):
    """The drive's departures from the rigid linear model; every default is 'off'."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    coulomb_nm: float = Field(
        0.0, ge=0, le=100, description="F_c, Nm at the motor: Coulomb level (omega > 0)"
    )
    coulomb_negative_nm: float | None = Field(
        None, ge=0, le=100, description="F_c for omega < 0, Nm; none: the same as coulomb_nm"
    )
    breakaway_nm: float | None = Field(
        None,
        ge=0,
        le=100,
        description="F_s, Nm: Stribeck static level near rest (>= coulomb_nm); none: no Stribeck",
    )
    stribeck_velocity: float = Field(
        0.5, gt=0, le=100, description="omega_s, rad/s: the Stribeck decay"
    )
    coulomb_velocity: float = Field(
        0.02, gt=0, le=10, description="omega_c, rad/s: sign regularisation"
    )
    backlash_rad: float = Field(
        0.0, ge=0, le=0.5, description="g, rad at the load side: total gear backlash"
    )
    cogging_nm: float = Field(
        0.0, ge=0, le=100, description="A, Nm: cogging ripple amplitude at the motor"
    )
    cogging_periods: int = Field(
        12, ge=1, le=1000, description="p, cogging periods per motor revolution (poles, slots)"
    )
    delay_ticks: int = Field(
        0, ge=0, le=20, description="feedback transport delay, whole sample periods"
    )
    voltage_saturation: float | None = Field(
        None,
        gt=0,
        le=100,
        description="V: the amplifier's output clips here (commands up to the range are accepted)",
    )
    torque_saturation: float | None = Field(
        None, gt=0, le=1e3, description="Nm: the current limit clips the motor torque"
    )
    encoder_direction: Literal[1, -1] = Field(
        1, description="-1: the encoder counts against the motor's torque (reversed wiring)"
    )

    @model_validator(mode="after")
    def _breakaway_above_coulomb(self) -> NonIdealConfig:
        if self.breakaway_nm is not None and self.breakaway_nm < max(
            self.coulomb_nm, self.coulomb_negative_nm or 0.0
        ):
            raise ValueError(
                f"breakaway_nm: {self.breakaway_nm:g} Nm must be >= the Coulomb level (a Stribeck peak)"
            )
        return self

    @property
    def exact(self) -> bool:
        """Every knob off: the plant is the exact PME1R joint."""
        return self == NonIdealConfig()

    @property
    def physics_exact(self) -> bool:
        """No knob that changes the physics (the delay acts on the feedback, not the plant)."""
        return self.model_copy(update={"delay_ticks": 0}) == NonIdealConfig()

    def friction_level(self, total_inertia: float) -> tuple[float, float]:
        """``(positive, negative)`` Coulomb levels as accelerations, rad/s^2 (F_c / J)."""
        negative = self.coulomb_nm if self.coulomb_negative_nm is None else self.coulomb_negative_nm
        return self.coulomb_nm / total_inertia, negative / total_inertia


class NonIdealPhysics(PME1RPhysics):
    """:class:`PME1RPhysics` with the effects of a :class:`NonIdealConfig` on the motor side."""

    def __init__(self, params: PME1RParams | None, nonideal: NonIdealConfig, seed: int = 0) -> None:
        self.nonideal = nonideal
        super().__init__(params, seed)

    def _fastest_rate(self) -> float:
        n = self.nonideal
        peak = max(n.coulomb_nm, n.coulomb_negative_nm or 0.0, n.breakaway_nm or 0.0)
        return max(super()._fastest_rate(), peak / self.params.motor_inertia / n.coulomb_velocity)

    def _is_linear(self) -> bool:
        # friction, cogging and backlash depend on the state: RK4 integrates them; the encoder's
        # direction and the delay act on the feedback, so without the rest the joint is still exact
        only_feedback = {"delay_ticks": 0, "encoder_direction": 1}
        return super()._is_linear() and self.nonideal.model_copy(update=only_feedback) == (
            NonIdealConfig()
        )

    def rigid_parameters(self, input_unit: str = "V") -> tuple[float, float, float]:
        """``(b, d, q)`` of the rigid approximation as the host sees it: in the encoder's direction."""
        b, d, q = super().rigid_parameters(input_unit)
        sign = self.nonideal.encoder_direction
        return sign * b, d, sign * q

    def measure(self) -> tuple[float, float]:
        """``(position_rad, velocity_rad_s)`` as the drive reports them: in the encoder's direction."""
        position, velocity = super().measure()
        sign = self.nonideal.encoder_direction
        return sign * position, sign * velocity

    def motor_torque_from_voltage(self, u_volts: float) -> float:
        limit = self.nonideal.voltage_saturation
        if limit is not None:
            u_volts = min(max(u_volts, -limit), limit)
        return self._saturate(super().motor_torque_from_voltage(u_volts))

    def advance_torque(self, torque_nm: float, dt: float) -> None:
        super().advance_torque(
            self._saturate(torque_nm) if math.isfinite(torque_nm) else torque_nm, dt
        )

    def _saturate(self, torque_nm: float) -> float:
        limit = self.nonideal.torque_saturation
        return torque_nm if limit is None else min(max(torque_nm, -limit), limit)

    def friction_torque(self, omega_m: float) -> float:
        """F(omega), Nm at the motor: Coulomb with Stribeck peak, smooth through zero."""
        n = self.nonideal
        if omega_m >= 0:
            level = n.coulomb_nm
        else:
            level = n.coulomb_nm if n.coulomb_negative_nm is None else n.coulomb_negative_nm
        if n.breakaway_nm is not None:
            level += (n.breakaway_nm - level) * math.exp(-((omega_m / n.stribeck_velocity) ** 2))
        return level * math.tanh(omega_m / n.coulomb_velocity) if level else 0.0

    def _derivative(self, x: tuple[float, ...]) -> tuple[float, float, float, float]:
        n = self.nonideal
        p = self.params
        theta_m, omega_m, theta_l, omega_l = x
        if not n.backlash_rad:
            omega_m_, accel_m, omega_l_, accel_l = super()._derivative(x)
        else:
            ratio = p.gear_ratio
            twist = theta_m / ratio - theta_l
            half = 0.5 * n.backlash_rad
            if abs(twist) <= half:
                tau_link = 0.0  # in the gap: no contact, no link torque
            else:
                engaged = twist - math.copysign(half, twist)
                tau_link = p.link_stiffness * engaged + p.link_damping * (omega_m / ratio - omega_l)
            friction_m = (
                p.motor_coulomb * math.tanh(omega_m / p.coulomb_velocity)
                if p.motor_coulomb
                else 0.0
            )
            friction_l = (
                p.load_coulomb * math.tanh(omega_l / p.coulomb_velocity) if p.load_coulomb else 0.0
            )
            accel_m = (
                self._torque - p.motor_damping * omega_m - friction_m - tau_link / ratio
            ) / p.motor_inertia
            accel_l = (tau_link - p.load_damping * omega_l - friction_l) / p.load_inertia
            omega_m_, omega_l_ = omega_m, omega_l
        extra = -self.friction_torque(omega_m)
        if n.cogging_nm:
            extra -= n.cogging_nm * math.sin(n.cogging_periods * theta_m)
        return omega_m_, accel_m + extra / p.motor_inertia, omega_l_, accel_l


class TransportDelay:
    """Holds each measurement back by ``ticks`` samples (the first ``ticks`` repeat the first)."""

    def __init__(self, ticks: int) -> None:
        self.ticks = ticks
        self._queue: deque[tuple[float, float]] = deque(maxlen=ticks + 1)

    def push(self, measurement: tuple[float, float]) -> tuple[float, float]:
        """Take the newest measurement, return the one due now (``ticks`` samples old)."""
        if not self._queue:
            self._queue.extend([measurement] * self.ticks)
        self._queue.append(measurement)
        return self._queue[0]


def make_physics(params: PME1RParams, nonideal: NonIdealConfig, seed: int = 0) -> PME1RPhysics:
    """The exact physics when no knob changes it, else :class:`NonIdealPhysics`."""
    if nonideal.physics_exact:
        return PME1RPhysics(params, seed=seed)
    return NonIdealPhysics(params, nonideal, seed=seed)
