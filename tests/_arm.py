"""Shared helpers for the arm tests: loops from the shipped configs, one jitted simulate."""

import functools

import equinox as eqx
import jax.numpy as jnp

import robust_adp as radp
from robust_adp.config import build_loop, build_settings, load_config

from .conftest import CONFIGS

W_STAR = jnp.array([2.0, -4.0, 3.0, 2.5, 1.0, 1.0, 1.0, 0.5])


@functools.cache
def config(name: str, *overrides: str):
    return load_config(CONFIGS / f"{name}.toml", list(overrides))


def loop(name: str, *overrides: str) -> radp.ClosedLoop:
    return build_loop(config(name, *overrides))


def settings(name: str, *overrides: str) -> radp.SolverSettings:
    return build_settings(config(name, *overrides).sim)


# One jit for every test: loops of the same structure share the compiled function.
simulate = eqx.filter_jit(radp.simulate)


def signals_at(loop_: radp.ClosedLoop, e1, s, q_ref):
    """Error signals of `loop_` at the augmented state `X = [e1, s, q_ref]`."""
    a1 = loop_.error_system.a1
    velocity = loop_.reference.vector_field(q_ref)
    plant_state = radp.plants.MechanicalState(q=q_ref - e1, dq=velocity + a1 @ e1 - s)
    return loop_.error_system(loop_.model, plant_state, loop_.reference, q_ref)
