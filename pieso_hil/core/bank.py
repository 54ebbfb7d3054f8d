"""N PIESO observers of one shape stepped together: one numpy call per operation for all axes.

Same shape: the same order n, the same regressor terms (one :data:`ArrayRegressor` evaluates them
for every axis) and the same adaptation law. Everything else is per axis: input gain, bandwidth,
gamma, bounds, hold-off, rates, ``max_interval_s``, initial states and each sample's ``dt``.

Axis i follows exactly the arithmetic of :meth:`pieso_hil.core.observer.PIESO.step` (midpoint
prediction, current-estimator correction, projected gradient or normalized adaptation, hold-off,
freeze, sub-stepped prediction over long intervals); only the order of floating-point sums in the
matrix products may differ. Pure math: no CAN, no clock, no files.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Callable, Sequence

import numpy as np

from pieso_hil.core.discretisation import DiscreteObserverModel, discretise
from pieso_hil.core.observer import (
    _MODEL_CACHE_SIZE,
    PIESO,
    ObserverDiverged,
    ObserverSettings,
    Regressor,
)
from pieso_hil.core.projection import check_start

__all__ = ["BANK_MIN_AXES", "ArrayRegressor", "BankDiverged", "BankMember", "ObserverBank"]

#: a loop banks groups of at least this many axes by default: below it one bank step costs more
#: than the single steps it replaces (docs/observer-bank.md, "Cost")
BANK_MIN_AXES = 8

ArrayRegressor = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]
"""``psi(t, x, u) -> (N, k)`` with ``t`` (N,) s, ``x`` (N, n), ``u`` (N,): axis i's row is i's psi
(:func:`pieso_hil.core.formula.compile_array_vector` compiles one from the config's formulas)."""


class BankDiverged(ObserverDiverged):
    """Some axes' estimates left the finite numbers; those axes kept their state, the others
    completed the step."""

    def __init__(self, message: str, axes: tuple[int, ...]) -> None:
        super().__init__(message)
        self.axes = axes


def _column(
    values: Sequence[float] | float | None, count: int, default: float, name: str
) -> np.ndarray:
    array = (
        np.full(count, default, dtype=float)
        if values is None
        else np.array(np.broadcast_to(np.asarray(values, dtype=float), (count,)))
    )
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be finite")
    return array


class ObserverBank:
    """N discrete-time PIESOs; :meth:`step` takes one sample per axis, each with its own ``dt``.

    Arrays are (N, ...) with axis i in row i. The sampled model of each axis's distinct ``dt`` is
    computed once and cached per axis (the last 64), as :class:`PIESO` does.
    """

    def __init__(
        self,
        settings: Sequence[ObserverSettings],
        regressor: ArrayRegressor,
        z0: Sequence[Sequence[float]] | np.ndarray | None = None,
        theta0: Sequence[Sequence[float]] | np.ndarray | None = None,
        t0: Sequence[float] | float = 0.0,
    ) -> None:
        if not settings:
            raise ValueError("an observer bank needs at least one axis")
        first = settings[0]
        for axis, other in enumerate(settings):
            if (other.order, other.parameter_count, other.law) != (
                first.order,
                first.parameter_count,
                first.law,
            ):
                raise ValueError(
                    f"axis {axis}: every observer of a bank needs order {first.order}, "
                    f"{first.parameter_count} parameters and law {first.law!r}, got order {other.order}, "
                    f"{other.parameter_count} parameters and law {other.law!r}"
                )
        self.settings = tuple(settings)
        self.regressor = regressor
        count, n, m = len(settings), first.order, first.extended_order
        self.count, self._n, self._m = count, n, m
        self._normalized = first.law == "normalized"

        def per_axis(name: str) -> np.ndarray:
            return np.array([getattr(s, name) for s in settings], dtype=float)

        self._b = per_axis("input_gain")
        self._bandwidth = per_axis("bandwidth")
        self._hold_off = per_axis("hold_off_s")
        self._max_rate = per_axis("max_rate")
        self._floor = per_axis("normalization_floor")
        self._max_interval = per_axis("max_interval_s")
        self._gamma = np.array([s.gamma for s in settings], dtype=float)
        self._lower = np.array([s.lower for s in settings], dtype=float)
        self._upper = np.array([s.upper for s in settings], dtype=float)
        k = first.parameter_count
        self._w = np.zeros((count, m + 2))  # row i: [z_hat; v; y] of axis i
        self._z = self._w[:, :m]
        self._theta = np.zeros((count, k))
        self._psi = np.zeros((count, k))
        self._stacked = np.zeros((count, m, m + 2))
        self._half = np.zeros((count, m, m + 1))
        self._model_dt = np.full(count, -1.0)
        self._models: list[OrderedDict[float, DiscreteObserverModel]] = [
            OrderedDict() for _ in range(count)
        ]
        self.frozen = np.zeros(count, dtype=bool)
        self.steps = np.zeros(count, dtype=np.int64)
        self.gaps = np.zeros(count, dtype=np.int64)  # intervals longer than max_interval_s
        self.t = np.zeros(count)
        self._t_start = np.zeros(count)
        self._adapt_from = np.full(count, -math.inf)
        self.reset(z0, theta0, t0)

    # -- state -------------------------------------------------------------------------------
    def reset(
        self,
        z0: Sequence[Sequence[float]] | np.ndarray | None = None,
        theta0: Sequence[Sequence[float]] | np.ndarray | None = None,
        t0: Sequence[float] | float = 0.0,
    ) -> None:
        """Set every axis's ``z_hat(t0)`` (N, m), ``theta_hat(t0)`` (N, k) and ``t0`` (s)."""
        count, m, k = self.count, self._m, self._theta.shape[1]
        z0_arr = np.zeros((count, m)) if z0 is None else np.asarray(z0, dtype=float)
        theta0_arr = np.zeros((count, k)) if theta0 is None else np.asarray(theta0, dtype=float)
        if z0_arr.shape != (count, m):
            raise ValueError(f"z0 must be (N, m) = ({count}, {m}), got {z0_arr.shape}")
        if theta0_arr.shape != (count, k):
            raise ValueError(f"theta0 must be (N, k) = ({count}, {k}), got {theta0_arr.shape}")
        if not (np.all(np.isfinite(z0_arr)) and np.all(np.isfinite(theta0_arr))):
            raise ValueError("z0 and theta0 must be finite")
        if theta0 is not None:  # as PIESO.reset checks it
            for row, settings in enumerate(self.settings):
                check_start(
                    theta0_arr[row],
                    self._lower[row],
                    self._upper[row],
                    settings.parameter_names,
                    f"axis {row}'s ",
                )
        self._z[:] = z0_arr
        self._theta[:] = theta0_arr
        self.t[:] = _column(t0, count, 0.0, "t0")
        self._t_start[:] = self.t
        self._adapt_from[:] = -math.inf
        self.steps[:] = 0

    @property
    def z_hat(self) -> np.ndarray:
        """(N, m) extended state estimates ``[x_hat; delta_hat]`` (a copy)."""
        return self._z.copy()

    @property
    def x_hat(self) -> np.ndarray:
        """(N, n) state estimates (a copy)."""
        return self._z[:, : self._n].copy()

    @property
    def total_disturbance(self) -> np.ndarray:
        """(N,) ``delta_hat = z_hat_m`` of every axis (a copy)."""
        return self._z[:, self._m - 1].copy()

    @property
    def theta_hat(self) -> np.ndarray:
        """(N, k) parameter estimates (a copy)."""
        return self._theta.copy()

    @property
    def regressor_row(self) -> np.ndarray:
        """(N, k) ``psi`` at the last corrected estimates: the bank's own buffer, do not write."""
        return self._psi

    @property
    def adapting(self) -> np.ndarray:
        """(N,) whether each axis's last step updated ``theta_hat``."""
        return (
            ~self.frozen & (self.t - self._t_start >= self._hold_off) & (self.t >= self._adapt_from)
        )

    def freeze(self, axis: int | None = None) -> None:
        """Hold ``theta_hat`` of one axis (all without ``axis``); the state estimates go on."""
        self.frozen[slice(None) if axis is None else axis] = True

    def resume(self, axis: int | None = None) -> None:
        self.frozen[slice(None) if axis is None else axis] = False

    def model(self, axis: int, dt: float) -> DiscreteObserverModel:
        """Axis ``axis``'s sampled model for exactly this ``dt``."""
        models = self._models[axis]
        cached = models.get(dt)
        if cached is None:
            cached = discretise(self._m, float(self._bandwidth[axis]), dt)
            models[dt] = cached
            if len(models) > _MODEL_CACHE_SIZE:
                models.popitem(last=False)
        return cached

    # -- the step ----------------------------------------------------------------------------
    def step(
        self, y: np.ndarray, u: np.ndarray, dt: np.ndarray, where: np.ndarray | None = None
    ) -> None:
        """Take every axis's sample ``y[i]`` ending an interval of ``dt[i]`` s held at ``u[i]``.

        ``where`` (N,) bool: only those axes take a sample (the others' entries are not read and
        their state does not change); None: every axis.
        Raises ``ValueError`` for any ``dt <= 0`` or non-finite input (no axis changes), and
        :class:`BankDiverged` after the step if some axes' estimates are no longer finite.
        """
        y = np.asarray(y, dtype=float)
        u = np.asarray(u, dtype=float)
        dt = np.asarray(dt, dtype=float)
        count, n, m = self.count, self._n, self._m
        if y.shape != (count,) or u.shape != (count,) or dt.shape != (count,):
            raise ValueError(
                f"y, u and dt must each have N = {count} entries, got {y.shape}, {u.shape}, {dt.shape}"
            )
        active: np.ndarray | None = None
        if where is not None:
            active = np.asarray(where, dtype=bool)
            if active.shape != (count,):
                raise ValueError(f"where must have N = {count} entries, got {active.shape}")
            if not active.any():
                return
            if active.all():
                active = None
            else:
                y, u, dt = self._stand_ins(active, y, u, dt)
        if not (
            (dt > 0.0).all()
            and np.isfinite(y).all()
            and np.isfinite(u).all()
            and np.isfinite(dt).all()
        ):
            raise ValueError(
                f"observer bank step needs finite y, u and dt > 0, got y={y}, u={u}, dt={dt}"
            )
        diverged: list[int] = []
        long = dt > self._max_interval
        if active is not None:
            long &= active
        if long.any():
            dt = dt.copy()
            skip = np.zeros(count, dtype=bool)
            for axis in np.flatnonzero(long):
                h = self._predict_gap(int(axis), float(u[axis]), float(dt[axis]))
                if h is None:
                    diverged.append(int(axis))
                    skip[axis] = True
                else:
                    dt[axis] = h
        else:
            skip = None
        changed = dt != self._model_dt
        for axis in np.flatnonzero(changed) if changed.any() else ():
            model = self.model(int(axis), float(dt[axis]))
            self._stacked[axis] = model.stacked
            self._half[axis] = model.half
            self._model_dt[axis] = dt[axis]
        w, z, theta = self._w, self._z, self._theta

        b_u = self._b * u
        psi = self.regressor(self.t, z[:, :n], u)
        w[:, m] = b_u + np.einsum("ik,ik->i", psi, theta)
        # the midpoint prediction, as PIESO.step (there: why)
        z_half = np.matmul(self._half, w[:, : m + 1, None])[:, :, 0]
        psi = self.regressor(self.t + 0.5 * dt, z_half[:, :n], u)
        w[:, m] = b_u + np.einsum("ik,ik->i", psi, theta)
        w[:, m + 1] = y
        z_next = np.matmul(self._stacked, w[:, :, None])[:, :, 0]
        finite = np.isfinite(z_next[:, m - 1])
        taking = active if skip is None else (~skip if active is None else active & ~skip)
        ok = finite if taking is None else finite & taking
        if ok.all():
            z[:] = z_next
            self.t += dt
            self.steps += 1
        else:
            lost = ~finite if taking is None else ~finite & taking
            diverged.extend(int(a) for a in np.flatnonzero(lost))
            z[ok] = z_next[ok]
            self.t[ok] += dt[ok]
            self.steps[ok] += 1

        psi = self.regressor(self.t, z[:, :n], u)
        self._psi[ok] = psi[ok]
        adapt = (
            ok
            & ~self.frozen
            & (self.t - self._t_start >= self._hold_off)
            & (self.t >= self._adapt_from)
        )
        if adapt.any():
            tau = self._gamma * psi
            scale = z[:, m - 1] * dt
            if self._normalized:
                scale *= self._max_rate / (self._floor + np.einsum("ik,ik->i", psi, tau))
            tau *= scale[:, None]
            updated = np.minimum(np.maximum(theta + tau, self._lower), self._upper)
            np.copyto(theta, updated, where=adapt[:, None])
        if diverged:
            axes = tuple(sorted(diverged))
            raise BankDiverged(
                f"observer state of axes {list(axes)} is no longer finite at t = {self.t[list(axes)]} s",
                axes,
            )

    def _stand_ins(
        self, active: np.ndarray, y: np.ndarray, u: np.ndarray, dt: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Finite values in the rows of axes that take no sample (their results are dropped): the
        estimate for ``y``, zero input, and the interval of their current model (so no new model
        is computed), else the shortest interval taken now."""
        fallback = np.minimum(float(np.min(dt[active])), self._max_interval)
        idle_dt = np.where(self._model_dt > 0.0, self._model_dt, fallback)
        return (
            np.where(active, y, self._z[:, 0]),
            np.where(active, u, 0.0),
            np.where(active, dt, idle_dt),
        )

    def _predict_gap(self, axis: int, u: float, dt: float) -> float | None:
        """As ``PIESO._predict_gap`` for one axis: predict all but the last sub-step of a long
        interval; returns the last sub-step's length, or None (state as it was) if it diverged."""
        count = math.ceil(dt / self._max_interval[axis])
        h = dt / count
        model = self.model(axis, h)
        n, m = self._n, self._m
        z, theta = self._z[axis], self._theta[axis]
        z_before, t_before = z.copy(), float(self.t[axis])
        b_u = float(self._b[axis]) * u
        t = self.t[axis : axis + 1].copy()
        u_row = np.array([u])
        w = np.empty(m + 1)
        for _ in range(count - 1):
            psi = self.regressor(t, z[None, :n], u_row)[0]
            w[:m] = z
            w[m] = b_u + float(psi @ theta)
            z_half = model.half @ w
            psi = self.regressor(t + 0.5 * h, z_half[None, :n], u_row)[0]
            w[m] = b_u + float(psi @ theta)
            z[:] = model.phi @ z + model.gamma_d * w[m]
            t += h
        if not np.all(np.isfinite(z)):
            z[:] = z_before
            self.t[axis] = t_before
            return None
        self.t[axis] = t[0]
        self.gaps[axis] += 1
        self._adapt_from[axis] = t[0] + h + 5.0 / self._bandwidth[axis]
        return h


def _row_attribute(name: str, kind: type) -> property:
    """A PIESO scalar attribute that is the bank's array ``name`` at the member's row."""

    def get(self: BankMember) -> object:
        return kind(getattr(self.bank, name)[self.axis])

    def set_(self: BankMember, value: object) -> None:
        getattr(self.bank, name)[self.axis] = value

    return property(get, set_)


class BankMember(PIESO):
    """Axis ``axis`` of a bank as a :class:`~pieso_hil.core.observer.PIESO` of its own.

    Its state is the bank's row (arrays are views, scalars the bank's entries), so a bank step
    is seen at once, and :meth:`step` is ``PIESO.step`` itself on that row: one axis with a
    sample when the others have none costs what a single observer does, exactly as one would.
    """

    t = _row_attribute("t", float)
    steps = _row_attribute("steps", int)
    gaps = _row_attribute("gaps", int)
    frozen = _row_attribute("frozen", bool)
    _t_start = _row_attribute("_t_start", float)
    _adapt_from = _row_attribute("_adapt_from", float)

    def __init__(self, bank: ObserverBank, axis: int, regressor: Regressor) -> None:
        # not PIESO.__init__: the state is the bank's; the rest as PIESO builds it
        self.bank, self.axis = bank, axis
        m, k = self._tune(bank.settings[axis], regressor)
        self._w = bank._w[axis]  # [z_hat; v; y], the layout of PIESO's own
        self._z = bank._z[axis]
        self._theta = bank._theta[axis]
        self._psi = bank._psi[axis]
        self._z_next = np.empty(m)
        self._tau = np.empty(k)
        self._models = bank._models[axis]  # one cache of sampled models for both paths
        self._model: DiscreteObserverModel | None = None
        self._model_dt = -1.0
        self.adaptation_gate = None  # the bank has none: axes with one are not banked
