"""A user's own system as a plugin file beside its config: a pendulum under RISE, for the tests
of what a plugin config gets (the cache of traced solves, tuning's gradient check, tuned.toml's
plugin path, the phase lines)."""

from pathlib import Path

PLUGIN = '''"""A pendulum: a point mass m on a massless rod of length l, q from hanging down."""

import jax.numpy as jnp

GRAVITY = 9.81


def mass_matrix(q, p):
    return jnp.reshape(p["m"] * p["l"] ** 2, (1, 1))


def gravity(q, p):
    return p["m"] * GRAVITY * p["l"] * jnp.sin(q)


def reference(t, p):
    return p["amplitude"] * jnp.sin(p["frequency"] * t)
'''

CONFIG = """description = "a pendulum from a plugin under RISE"
plugins = ["pendulum.py"]

[plant]
kind = "euler_lagrange"
dimension = 1
M = "pendulum:mass_matrix"
G = "pendulum:gravity"
parameters = { m = [1.0], l = [0.5] }

[initial]
q = [0.0]
dq = [0.0]

[reference]
kind = "function"
function = "pendulum:reference"
parameters = { amplitude = [1.0], frequency = [2.0] }

[error_system]
kind = "sliding_variable"
a1 = [[5.0]]

[controller]
kind = "rise"
ks = [20.0]
alpha = [5.0]
beta = 1.0
sign_width = 0.05

[sim]
t1 = 0.2
rtol = 1e-7
atol = 1e-7
output_dt = 0.01
"""


def write(directory: Path) -> Path:
    """The plugin `pendulum.py` and its config `pendulum.toml` in `directory`; returns the
    config's path."""
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "pendulum.py").write_text(PLUGIN)
    config = directory / "pendulum.toml"
    config.write_text(CONFIG)
    return config
