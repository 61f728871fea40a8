"""Importing the package leaves global state alone: no matplotlib backend or pyplot, no JAX
or equinox setting changed (the CLI sets what it needs for itself)."""

import json
import subprocess
import sys
import textwrap

CHECK = textwrap.dedent(
    """
    import json, sys
    import equinox._errors, jax
    before = (dict(jax.config.values), equinox._errors.EQX_ON_ERROR)
    import robust_adp, robust_adp.app.config, robust_adp.sweep, robust_adp.tune
    import robust_adp.app._figures, robust_adp.app.sweep._plot, robust_adp.app._reproduce
    after = (dict(jax.config.values), equinox._errors.EQX_ON_ERROR)
    print(json.dumps({
        "pyplot": "matplotlib.pyplot" in sys.modules,
        "jax_config_changed": sorted(
            k for k in before[0] if repr(before[0][k]) != repr(after[0].get(k))
        ),
        "eqx_on_error_changed": before[1] != after[1],
    }))
    """
)


def test_importing_the_package_sets_no_global_state():
    env = {"PATH": "/usr/bin:/bin", "MPLBACKEND": ""}
    proc = subprocess.run(
        [sys.executable, "-I", "-c", CHECK], capture_output=True, text=True, env=env, check=True
    )
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out == {"pyplot": False, "jax_config_changed": [], "eqx_on_error_changed": False}
