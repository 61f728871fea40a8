"""Shared helpers for the arm tests: loops from the shipped configs, one jitted simulate."""

import functools

import equinox as eqx
import jax.numpy as jnp

import robust_adp as radp
from robust_adp import SimulationSettings
from robust_adp.app.config import load_config

from .conftest import CONFIGS

W_STAR = jnp.array([2.0, -4.0, 3.0, 2.5, 1.0, 1.0, 1.0, 0.5])


@functools.cache
def config(name: str, *overrides: str):
    return load_config(CONFIGS / f"{name}.toml", list(overrides))


def loop(name: str, *overrides: str) -> radp.ClosedLoop:
    return config(name, *overrides).loop


_WINDOW = ("t0", "sample_dt", "output_dt")


def settings(name: str, *overrides: str) -> dict:
    """`simulate`'s solver keywords (solver, step-size controller, limits) of a config."""
    options = config(name, *overrides).sim.simulate_options()
    return {k: v for k, v in options.items() if k not in _WINDOW}


def solver(**names) -> dict:
    """`simulate`'s solver keywords from the names a config's `[sim]` table uses
    (`solver="rk4", adaptive=False, dt=1e-3`, `rtol=1e-9`, ...)."""
    options = SimulationSettings(t1=1.0, **names).simulate_options()
    return {k: v for k, v in options.items() if k not in _WINDOW}


# One jit for every test: loops of the same structure share the compiled function.
simulate = eqx.filter_jit(radp.simulate)


def signals_at(loop_: radp.ClosedLoop, e1, s, q_ref):
    """Error signals of `loop_` at the augmented state `X = [e1, s, q_ref]`."""
    a1 = loop_.error_system.a1
    velocity = loop_.reference.vector_field(q_ref)
    plant_state = radp.plants.MechanicalState(q=q_ref - e1, dq=velocity + a1 @ e1 - s)
    return loop_.error_system(loop_.model, plant_state, loop_.reference, q_ref)
