"""The `[sim]` and `[metrics]` tables of a config: how a loop is simulated and measured."""

import dataclasses
import math

import diffrax as dfx
import equinox as eqx
import numpy as np
from jaxtyping import Array, Float

from .. import _checks
from ..metrics import RMSE_REDUCTIONS
from ._simulate import SOLVERS

# Grid indices are 32-bit in parts of XLA; a grid this long is far beyond any memory anyway.
_MAX_GRID_POINTS = 2**31 - 1


class SimulationSettings(eqx.Module):
    """The time window, sampling and solver of a run (`[sim]`).

    **Arguments:**

    - `t1`: the end time, in s; `t0`: the start (0 s).
    - `solver`: a key of `SOLVERS` (`tsit5` default; `tsit5_unrolled` the same method, faster
      under vmap, slower to compile; `kvaerno5` for stiff loops).
    - `adaptive`: PID step-size control with `rtol`/`atol` (default), or fixed steps of `dt`.
    - `dt`: the fixed step, or the first step of an adaptive solve, in s (None: diffrax's
      guess).
    - `max_steps`: step limit of one solve (a solve that hits it is reported, not raised);
      `max_events`: the most discrete events (covariance resets) one run may apply.
    - `sample_dt`: the metric sampling step, in s (RMSE (3.44), energy (3.45)); `output_dt`:
      the stored trajectory's step, in s. Both must divide `t1 - t0`.
    """

    t1: float = eqx.field(static=True)
    t0: float = eqx.field(static=True, default=0.0)
    solver: str = eqx.field(static=True, default="tsit5")
    adaptive: bool = eqx.field(static=True, default=True)
    rtol: float = eqx.field(static=True, default=1e-7)
    atol: float = eqx.field(static=True, default=1e-7)
    dt: float | None = eqx.field(static=True, default=None)
    max_steps: int = eqx.field(static=True, default=2_000_000)
    max_events: int = eqx.field(static=True, default=256)
    sample_dt: float = eqx.field(static=True, default=1e-3)
    output_dt: float = eqx.field(static=True, default=1e-2)

    def __check_init__(self):
        _checks.finite("t0", self.t0)
        _checks.positive("t1", self.t1)
        _checks.one_of("solver", self.solver, sorted(SOLVERS))
        _checks.boolean("adaptive", self.adaptive)
        for name in ("rtol", "atol", "sample_dt", "output_dt"):
            _checks.positive(name, getattr(self, name))
        if self.dt is not None:
            _checks.positive("dt", self.dt)
        for name in ("max_steps", "max_events"):
            if isinstance(getattr(self, name), bool) or not getattr(self, name) > 0:
                raise ValueError(f"{name}: must be a positive integer, got {getattr(self, name)}")
        length = self.t1 - self.t0
        if length <= 0:
            raise ValueError(f"t1: must be greater than t0 = {self.t0:g}, got {self.t1:g}")
        for name in ("sample_dt", "output_dt"):
            step = getattr(self, name)
            points = length / step
            if not points < _MAX_GRID_POINTS:
                raise ValueError(
                    f"{name}: t1 - t0 = {length:g} s in steps of {step:g} s is {points:.3g} "
                    f"grid points, more than the {_MAX_GRID_POINTS:.3g} a run can index; "
                    f"raise {name} or shorten the run"
                )
            count = round(points)
            if count < 1 or abs(count * step - length) > 1e-9 * max(1.0, abs(self.t1)):
                raise ValueError(f"{name}: must divide the run length t1 - t0 = {length:g}")
        if not self.adaptive:
            if self.dt is None:
                raise ValueError("dt: is required when adaptive = false")
            if length / self.dt > self.max_steps:
                raise ValueError(
                    f"max_steps: {self.max_steps} fixed steps of dt = {self.dt:g} s cover "
                    f"{self.max_steps * self.dt:g} s, short of t1 - t0 = {length:g} s "
                    f"(needs {math.ceil(length / self.dt)})"
                )

    def simulate_options(self) -> dict:
        """`simulate`'s keyword arguments for these settings: the solver and step-size
        controller objects the names stand for, the window and the sampling."""
        controller = (
            dfx.PIDController(rtol=self.rtol, atol=self.atol)
            if self.adaptive
            else dfx.ConstantStepSize()
        )
        return dict(
            t0=self.t0,
            solver=SOLVERS[self.solver](),
            stepsize_controller=controller,
            dt0=self.dt,
            max_steps=self.max_steps,
            max_events=self.max_events,
            sample_dt=self.sample_dt,
            output_dt=self.output_dt,
        )

    def without_reverse_mode(self) -> "SimulationSettings":
        """These settings for a run that is not reverse-differentiated: `tsit5` becomes
        `tsit5_unrolled` (the same method and steps, faster per step under vmap, slower to
        compile; docs/performance.md)."""
        if self.solver != "tsit5":
            return self
        return dataclasses.replace(self, solver="tsit5_unrolled")

    def describe(self) -> str:
        if self.adaptive:
            return f"{self.solver} adaptive (PID, rtol={self.rtol:g}, atol={self.atol:g})"
        return f"{self.solver} fixed step dt={self.dt:g}"


class MetricSettings(eqx.Module):
    """What the metrics of a run measure (`[metrics]`).

    **Arguments:**

    - `error_components`: which tracking-error components the RMSE (3.44) sums (None: all).
    - `rmse_reduction`: how the RMSE combines them (`metrics.rmse`): `"norm"` (default, the
      RMS of the error vector's norm, (3.44) as printed), `"mean"` (the RMS over samples and
      components alike) or `"sum"` (the sum of the components' RMS values).
    - `rmse_window`: `[start, stop]`, the RMSE over the samples at `start <= t <= stop` only
      (None: the whole run). The energy (3.45) always sums every sample.
    - `settle_fraction`: the observer counts as converged once `|Delta - Delta_hat|` stays
      below this fraction of its initial value (`metrics.settling_time`).
    - `ideal_weights`: the known optimal critic weights, for the weight-error metric (the
      arm's (3.39)); None where no closed form is known.
    - `integrals`: the RMSE and the energy in their continuous-time forms, integrated with
      the ODE (`sqrt(1/T int |e|^2 dt)`, `1/sample_dt int sum |tau| dt`,
      `metrics.rmse_of_integral`, `metrics.energy_of_integral`), instead of sums over the
      samples every `sample_dt` (the thesis's (3.44)-(3.45), the default). The two agree to
      the sampling's own error; the integrals need no sample grid, so a sweep then
      samples only what else it measures (the observer's convergence time).
    """

    error_components: tuple[int, ...] | None = eqx.field(static=True, default=None)
    rmse_reduction: str = eqx.field(static=True, default="norm")
    rmse_window: tuple[float, ...] | None = eqx.field(static=True, default=None)
    settle_fraction: float = eqx.field(static=True, default=0.01)
    ideal_weights: Float[Array, " N"] | None = None
    integrals: bool = eqx.field(static=True, default=False)

    def __check_init__(self):
        if self.error_components is not None:
            if not self.error_components or any(
                isinstance(c, bool) or not isinstance(c, int) or c < 0
                for c in self.error_components
            ):
                raise ValueError(
                    "error_components: must be a non-empty list of non-negative integers, "
                    f"got {list(self.error_components)}"
                )
        _checks.boolean("integrals", self.integrals)
        _checks.one_of("rmse_reduction", self.rmse_reduction, RMSE_REDUCTIONS)
        if self.rmse_window is not None:
            window = self.rmse_window
            if not (
                len(window) == 2
                and all(
                    isinstance(t, int | float) and not isinstance(t, bool) and math.isfinite(t)
                    for t in window
                )
                and window[0] < window[1]
            ):
                raise ValueError(
                    "rmse_window: must be [start, stop], two finite numbers with start < stop, "
                    f"got {list(window)}"
                )
        if self.integrals and self.rmse_window is not None:
            raise ValueError(
                "rmse_window: needs the samples, and integrals = true integrates over the "
                "whole run; leave one of them out"
            )
        if not 0 < self.settle_fraction < 1:
            raise ValueError(f"settle_fraction: must be in (0, 1), got {self.settle_fraction}")
        if self.ideal_weights is not None:
            _checks.shape("ideal_weights", self.ideal_weights, (None,))
            _checks.finite("ideal_weights", np.asarray(self.ideal_weights))
