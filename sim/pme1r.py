"""Physics of the PME1R joint (paper, Section 5): a geared PMSM, a compliant link and a load.

Knows nothing of CAN or real time: :meth:`PME1RPhysics.advance` integrates a given interval.

State (motor side m, load side l): ``theta_m`` rad, ``omega_m`` rad/s (motor shaft), ``theta_l`` rad,
``omega_l`` rad/s (load, after the gear of ratio N)::

    tau_link = k (theta_m / N - theta_l) + c (omega_m / N - omega_l)              [Nm, load side]
    J_m omega_m' = tau_m - c_m omega_m - F_m(omega_m) - tau_link / N
    J_l omega_l' = tau_link - c_l omega_l - F_l(omega_l)
    tau_m = K (sat_10V(u) + u_0)        (voltage input, amplifier clamp +-10 V and offset u_0)
    F(omega) = f_c tanh(omega / omega_c)  (Coulomb friction, regularised over omega_c rad/s)

Rigid approximation (k -> inf, so theta_l = theta_m / N, and f_c = 0), eliminating tau_link::

    (J_m + J_l / N^2) omega_m' = K u + K u_0 - (c_m + c_l / N^2) omega_m
    => x2' = b u + d x2 + q,  b = K / J,  d = -(c_m + c_l / N^2) / J,  q = K u_0 / J = b u_0,
       with J = J_m + J_l / N^2 and x2 = omega_m.

The defaults give J = 1e-3 kg m^2, K = 25.3 * J = 0.0253 Nm/V, c_m + c_l / N^2 = 1.54 * J and
u_0 = q / b = -0.50 / 25.3 V: exactly the paper's identified plant (58), b = 25.3, d = -1.54,
q = -0.50. Coulomb friction defaults to 0 so (58) stays exact; with f_c > 0 the plant is nonlinear
and (58) is only its viscous part (q then varies by -(f_c,m + f_c,l / N) sign(omega_m) / J).
The default link (k = 15 Nm/rad, c = 0.06 Nm s/rad) resonates near 4 Hz with damping ratio 0.05.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

__all__ = [
    "PAPER_RIGID",
    "LinearModes",
    "PME1RParams",
    "PME1RPhysics",
    "PhysicsState",
    "state_matrices",
]

#: The paper's identified plant (58): b (rad/s^2/V), d (1/s), q (rad/s^2).
PAPER_RIGID = (25.3, -1.54, -0.50)

_B, _D, _Q = PAPER_RIGID
_J_MOTOR = 4.0e-4
_J_LOAD = 0.06
_GEAR = 10.0
_J_TOTAL = _J_MOTOR + _J_LOAD / _GEAR**2
_C_LOAD = 0.034
_C_MOTOR = -_D * _J_TOTAL - _C_LOAD / _GEAR**2  # motor viscous + back-EMF: 1.2e-3 Nm s/rad


class PME1RParams(BaseModel):
    """Physical parameters and measurement model of the PME1R joint (defaults: the paper's (58))."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    motor_inertia: float = Field(
        _J_MOTOR, gt=0, le=10, description="J_m, kg m^2 (rotor and gear input)"
    )
    load_inertia: float = Field(
        _J_LOAD, gt=0, le=1e3, description="J_l, kg m^2 (arm, about the joint)"
    )
    gear_ratio: float = Field(_GEAR, ge=1, le=1e4, description="N, motor turns per load turn")
    link_stiffness: float = Field(15.0, gt=0, le=1e7, description="k, Nm/rad at the load side")
    link_damping: float = Field(0.06, ge=0, le=1e4, description="c, Nm s/rad at the load side")
    torque_per_volt: float = Field(
        _B * _J_TOTAL, gt=0, le=1e3, description="K, motor Nm per amplifier V"
    )
    motor_damping: float = Field(
        _C_MOTOR, ge=0, le=1e3, description="c_m, Nm s/rad: viscous + back-EMF"
    )
    load_damping: float = Field(_C_LOAD, ge=0, le=1e4, description="c_l, Nm s/rad")
    motor_coulomb: float = Field(0.0, ge=0, le=1e3, description="f_c,m, Nm")
    load_coulomb: float = Field(0.0, ge=0, le=1e4, description="f_c,l, Nm")
    coulomb_velocity: float = Field(
        0.05, gt=0, le=100, description="omega_c, rad/s: Coulomb regularisation"
    )
    amplifier_offset: float = Field(
        _Q / _B, ge=-1, le=1, description="u_0, V added by the amplifier"
    )
    voltage_limit: float = Field(10.0, gt=0, le=100, description="amplifier clamp, +-V")
    torque_limit: float = Field(
        0.5, gt=0, le=1e3, description="torque-input clamp, +-Nm (ODrive personality)"
    )
    # only where Coulomb friction makes the motion nonlinear (the linear joint is solved exactly);
    # up to 10 ms: the substep is also kept below 1 / the fastest mode's rate, so RK4 stays accurate
    max_step: float = Field(
        5e-4, gt=0, le=1e-2, description="longest RK4 substep with Coulomb friction, s"
    )
    encoder_lines: int = Field(
        4096, ge=1, le=1 << 20, description="encoder lines per motor revolution"
    )
    encoder_quadrature: int = Field(
        4, ge=1, le=4, description="counts per line (4: quadrature decoding)"
    )
    velocity_noise: float = Field(
        0.5, ge=0, le=100, description="white velocity noise standard deviation, rad/s"
    )

    @property
    def total_inertia(self) -> float:
        """J = J_m + J_l / N^2, kg m^2 at the motor shaft."""
        return self.motor_inertia + self.load_inertia / self.gear_ratio**2

    @property
    def encoder_resolution(self) -> float:
        """One encoder count, rad at the motor shaft."""
        return 2.0 * math.pi / (self.encoder_lines * self.encoder_quadrature)

    @property
    def resonance_hz(self) -> float:
        """Undamped natural frequency of the free two-mass link, Hz."""
        k_motor = self.link_stiffness / self.gear_ratio**2
        j_load_motor = self.load_inertia / self.gear_ratio**2
        return math.sqrt(k_motor * (1.0 / self.motor_inertia + 1.0 / j_load_motor)) / (
            2.0 * math.pi
        )

    def rigid_parameters(self, input_unit: str = "V") -> tuple[float, float, float]:
        """``(b, d, q)`` of the rigid approximation x2' = b u + d x2 + q, for input in V or Nm.

        Coulomb friction is not part of it (exact when both Coulomb terms are 0, the default).
        """
        j = self.total_inertia
        d = -(self.motor_damping + self.load_damping / self.gear_ratio**2) / j
        if input_unit == "V":
            b = self.torque_per_volt / j
            return b, d, b * self.amplifier_offset
        if input_unit == "Nm":
            return 1.0 / j, d, 0.0
        raise ValueError(f"input_unit: 'V' or 'Nm', got {input_unit!r}")

    def with_rigid(self, b: float, d: float, q: float) -> PME1RParams:
        """A copy whose rigid approximation is ``(b, d, q)``: same inertias, link and damping split."""
        if not (b > 0 and d < 0):
            raise ValueError(f"with_rigid: need b > 0 and d < 0 (friction), got b={b}, d={d}")
        j = self.total_inertia
        damping = self.motor_damping + self.load_damping / self.gear_ratio**2
        scale = (-d * j) / damping if damping > 0 else 0.0
        update = {"torque_per_volt": b * j, "amplifier_offset": q / b}
        if damping > 0:
            update |= {
                "motor_damping": self.motor_damping * scale,
                "load_damping": self.load_damping * scale,
            }
        else:
            update["motor_damping"] = -d * j
        return self.model_copy(update=update)


@dataclass(frozen=True)
class PhysicsState:
    """The true state: motor and load angles (rad), velocities (rad/s), time (s), applied torque (Nm)."""

    time: float
    motor_position: float
    motor_velocity: float
    load_position: float
    load_velocity: float
    motor_torque: float


class PME1RPhysics:
    """The PME1R joint, stepped in simulated time: ``advance(u, dt)`` then ``measure()``.

    Input is held over each ``advance`` (zero-order hold). Without Coulomb friction the motion is
    linear and each interval is solved exactly (:class:`LinearModes`, the matrix exponential in the
    link's modes); with it, classical Runge-Kutta integrates equal substeps no longer than
    ``params.max_step`` and short enough for the link's fastest mode.
    ``measure()`` returns the quantised encoder position and the noisy velocity (seeded).
    """

    def __init__(self, params: PME1RParams | None = None, seed: int = 0) -> None:
        self.params = params if params is not None else PME1RParams()
        self._rng = np.random.default_rng(seed)
        self._x = (0.0, 0.0, 0.0, 0.0)
        self._time = 0.0
        self._torque = 0.0
        self._step = min(self.params.max_step, 1.0 / self._fastest_rate())
        self._modes = LinearModes.of(*state_matrices(self.params)) if self._is_linear() else None

    def _fastest_rate(self) -> float:
        """Largest |eigenvalue| of the linear part, or the Coulomb slope, 1/s (bounds the RK4 substep)."""
        p = self.params
        rate = float(np.max(np.abs(np.linalg.eigvals(state_matrices(p)[0]))))
        coulomb = max(p.motor_coulomb / p.motor_inertia, p.load_coulomb / p.load_inertia)
        return max(rate, coulomb / p.coulomb_velocity, 1.0)

    def _is_linear(self) -> bool:
        """True when the motion is linear in the state (no Coulomb term): then it is solved exactly."""
        return self.params.motor_coulomb == 0.0 and self.params.load_coulomb == 0.0

    @property
    def state(self) -> PhysicsState:
        theta_m, omega_m, theta_l, omega_l = self._x
        return PhysicsState(self._time, theta_m, omega_m, theta_l, omega_l, self._torque)

    @property
    def time(self) -> float:
        """Simulated time, s."""
        return self._time

    def rigid_parameters(self, input_unit: str = "V") -> tuple[float, float, float]:
        """``(b, d, q)`` of the rigid approximation; see :meth:`PME1RParams.rigid_parameters`."""
        return self.params.rigid_parameters(input_unit)

    def motor_torque_from_voltage(self, u_volts: float) -> float:
        """Motor torque, Nm, for amplifier input ``u_volts`` (clamped to +-voltage_limit, offset added)."""
        p = self.params
        u = min(max(u_volts, -p.voltage_limit), p.voltage_limit)
        return p.torque_per_volt * (u + p.amplifier_offset)

    def advance(self, u_volts: float, dt: float) -> None:
        """Integrate ``dt`` s with amplifier input ``u_volts`` held (non-finite input: 0 V)."""
        u = u_volts if math.isfinite(u_volts) else 0.0
        self._integrate(self.motor_torque_from_voltage(u), dt)

    def advance_torque(self, torque_nm: float, dt: float) -> None:
        """Integrate ``dt`` s with motor torque ``torque_nm`` held (clamped to +-torque_limit; non-finite: 0)."""
        limit = self.params.torque_limit
        tau = torque_nm if math.isfinite(torque_nm) else 0.0
        self._integrate(min(max(tau, -limit), limit), dt)

    def _integrate(self, torque_nm: float, dt: float) -> None:
        if dt < 0:
            raise ValueError(f"dt must be >= 0 s, got {dt}")
        self._torque = torque_nm
        if dt == 0:
            return
        if self._modes is not None:
            phi, gamma = self._modes.step(dt)
            self._x = tuple((phi @ self._x + gamma * torque_nm).tolist())
            self._time += dt
            return
        steps = max(1, math.ceil(dt / self._step - 1e-9))
        h = dt / steps
        x = self._x
        for _ in range(steps):
            x = self._rk4(x, h)
        self._x = x
        self._time += dt

    def _rk4(
        self, x: tuple[float, float, float, float], h: float
    ) -> tuple[float, float, float, float]:
        f = self._derivative
        k1 = f(x)
        k2 = f(tuple(xi + 0.5 * h * ki for xi, ki in zip(x, k1)))
        k3 = f(tuple(xi + 0.5 * h * ki for xi, ki in zip(x, k2)))
        k4 = f(tuple(xi + h * ki for xi, ki in zip(x, k3)))
        return tuple(
            xi + (h / 6.0) * (a + 2.0 * b + 2.0 * c + d)
            for xi, a, b, c, d in zip(x, k1, k2, k3, k4)
        )  # type: ignore[return-value]

    def _derivative(self, x: tuple[float, ...]) -> tuple[float, float, float, float]:
        p = self.params
        theta_m, omega_m, theta_l, omega_l = x
        n = p.gear_ratio
        tau_link = p.link_stiffness * (theta_m / n - theta_l) + p.link_damping * (
            omega_m / n - omega_l
        )
        friction_m = (
            p.motor_coulomb * math.tanh(omega_m / p.coulomb_velocity) if p.motor_coulomb else 0.0
        )
        friction_l = (
            p.load_coulomb * math.tanh(omega_l / p.coulomb_velocity) if p.load_coulomb else 0.0
        )
        accel_m = (
            self._torque - p.motor_damping * omega_m - friction_m - tau_link / n
        ) / p.motor_inertia
        accel_l = (tau_link - p.load_damping * omega_l - friction_l) / p.load_inertia
        return omega_m, accel_m, omega_l, accel_l

    def measure(self) -> tuple[float, float]:
        """``(position_rad, velocity_rad_s)`` of the motor shaft as the rig measures them now.

        Position: the encoder count nearest the true angle, times the resolution. Velocity: the true
        velocity plus white Gaussian noise of ``velocity_noise`` rad/s (seeded).
        """
        p = self.params
        theta_m, omega_m = self._x[0], self._x[1]
        resolution = p.encoder_resolution
        position = round(theta_m / resolution) * resolution
        noise = float(self._rng.normal(0.0, p.velocity_noise)) if p.velocity_noise > 0 else 0.0
        return position, omega_m + noise


def state_matrices(p: PME1RParams) -> tuple[np.ndarray, np.ndarray]:
    """``(A, B)`` of the joint without Coulomb friction: ``x' = A x + B tau_m``, x as in
    :class:`PhysicsState` (rad, rad/s, rad, rad/s), tau_m in Nm."""
    n, jm, jl = p.gear_ratio, p.motor_inertia, p.load_inertia
    k, c = p.link_stiffness, p.link_damping
    a = np.array(
        [
            [0.0, 1.0, 0.0, 0.0],
            [-k / (n * n * jm), -(p.motor_damping + c / (n * n)) / jm, k / (n * jm), c / (n * jm)],
            [0.0, 0.0, 0.0, 1.0],
            [k / (n * jl), c / (n * jl), -k / jl, -(c + p.load_damping) / jl],
        ]
    )
    return a, np.array([0.0, 1.0 / jm, 0.0, 0.0])


class LinearModes:
    """The exact zero-order-hold step of ``x' = A x + B tau`` in A's eigenvectors ``V``:
    ``Phi(dt) = V e^(Lambda dt) V^-1`` and ``Gamma(dt) = V [(e^(lambda dt) - 1) / lambda] V^-1 B``
    (``dt`` where lambda = 0, the joint's free rotation).

    A step costs a few microseconds for any ``dt`` (the emulator's intervals end at each frame's
    arrival, so in real time no two are equal), where RK4 at 0.5 ms took 150 us per 10 ms.
    """

    #: cond(V) above which the modes are too close to a double root to be trusted (RK4 then)
    MAX_CONDITION = 1e6
    _CACHED = 64  # intervals kept (simulated time repeats the sample period)

    def __init__(self, eigenvalues: np.ndarray, vectors: np.ndarray, input_modes: np.ndarray):
        self._eigenvalues = eigenvalues
        self._vectors = vectors
        self._inverse = np.linalg.inv(vectors)
        self._input_modes = input_modes
        self._steps: dict[float, tuple[np.ndarray, np.ndarray]] = {}

    @classmethod
    def of(cls, a: np.ndarray, b: np.ndarray) -> LinearModes | None:
        """The modes of ``(A, B)``, or None when A is (nearly) defective."""
        eigenvalues, vectors = np.linalg.eig(a)
        # the free rotation's root is 0 exactly; rounding leaves ~1e-16, which would grow
        eigenvalues[np.abs(eigenvalues) <= 1e-12 * np.max(np.abs(eigenvalues))] = 0.0
        if not np.linalg.cond(vectors) <= cls.MAX_CONDITION:
            return None
        return cls(eigenvalues, vectors, np.linalg.solve(vectors, b))

    def step(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """``(Phi, Gamma)`` over ``dt`` s: x(t + dt) = Phi x(t) + Gamma tau."""
        cached = self._steps.get(dt)
        if cached is not None:
            return cached
        lam = self._eigenvalues
        z = lam * dt
        # expm1 keeps (e^z - 1) / lambda accurate as lambda dt -> 0; lambda = 0 exactly: dt
        held = np.divide(np.expm1(z), lam, out=np.full_like(z, dt), where=lam != 0)
        phi = ((self._vectors * np.exp(z)) @ self._inverse).real
        gamma = (self._vectors @ (held * self._input_modes)).real
        if len(self._steps) >= self._CACHED:
            self._steps.clear()
        self._steps[dt] = (phi, gamma)
        return phi, gamma
