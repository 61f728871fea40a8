"""The config layer: shipped configs, one-line errors, overrides, `extends`, the builder.

Nothing here simulates.
"""

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from robust_adp import controllers, error_systems, learning, observers
from robust_adp._closed_loop import ClosedLoop
from robust_adp.app.config import (
    ConfigError,
    apply_overrides,
    build_study,
    load_config,
    read_raw,
)

SHIPPED = (
    "arm_rise.toml",
    "arm_tv_rise.toml",
    "arm_rise_printed.toml",
    "arm_tv_rise_printed.toml",
)

# The arm_rise.toml values the builder tests check against.
ARM_Q = np.array(
    [
        [40.0, 2.0, -4.0, 4.0],
        [2.0, 40.0, 4.0, -6.0],
        [-4.0, 4.0, 4.0, 0.0],
        [4.0, -6.0, 0.0, 4.0],
    ]
)
ARM_COVARIANCE0 = [100.0, 300.0, 300.0, 1.0, 1.0, 1.0, 1.0, 1.0]
EYE3 = "[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]"


def diff_paths(a, b, prefix=""):
    """Dotted paths (list indices included) where two plain dump trees differ."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = set()
        for key in a.keys() | b.keys():
            out |= diff_paths(a.get(key), b.get(key), f"{prefix}{key}.")
        return out
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        out = set()
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            out |= diff_paths(x, y, f"{prefix}{i}.")
        return out
    return set() if a == b else {prefix.rstrip(".")}


def assert_one_line_naming(error: ConfigError, key: str, mentions=()):
    message = str(error)
    assert message, "empty ConfigError message"
    assert "\n" not in message and "\r" not in message, f"not one line: {message!r}"
    assert "Traceback" not in message
    assert message.startswith(key), f"{message!r} does not name {key!r} first"
    for word in mentions:
        assert word in message, f"{message!r} does not mention {word!r}"


# --- shipped configs ----------------------------------------------------------------------


@pytest.mark.parametrize(
    "name, observer", [("vessel_no_ndo.toml", "none"), ("vessel_ndo.toml", "ndo")]
)
def test_vessel_configs_load_and_build(configs_dir, name, observer):
    study = load_config(configs_dir / name)
    loop = study.loop
    expected = observers.NonlinearDisturbanceObserver if observer == "ndo" else observers.NoObserver
    assert isinstance(loop.observer, expected)
    assert isinstance(loop.error_system, error_systems.KinematicErrorSystem)
    assert isinstance(loop.controller, controllers.NoRobustControl)
    assert loop.learner.Q_on == ("e_nu",)
    np.testing.assert_array_equal(loop.learner.Q, np.eye(3))
    assert isinstance(loop.learner.covariance_policy, learning.CovarianceReset)
    assert (
        float(loop.learner.covariance_policy.phi0),
        float(loop.learner.covariance_policy.phi1),
    ) == (20.0, 12.0)
    assert study.metrics.error_components == (0, 1, 2)


@pytest.mark.parametrize(
    "override, key",
    [
        ("plant.inertia=[[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]]", "plant.inertia"),
        ("observer.gain.matrix=[[1.0, 0.0], [0.0, 1.0]]", "observer"),
        ("observer.gain.scale=-390", "observer.gain.scale"),
        ("observer.gain.bogus=1", "observer.gain.bogus"),
        ("observer.gain.kind='bogus'", "observer.gain.kind"),
        ("learner.Q_on=['e1']", "learner.Q_on"),
        ("learner.basis='thesis_arm'", "learner"),
        ("initial.eta=[1.0, 2.0]", "initial.eta"),
        ("error_system.b_eta=0", "error_system.b_eta"),
    ],
)
def test_bad_vessel_configs(configs_dir, override, key):
    with pytest.raises(ConfigError) as info:
        load_config(configs_dir / "vessel_ndo.toml", [override])
    message = str(info.value)
    assert "\n" not in message and message.startswith(key), message


def test_the_four_thesis_configs_are_shipped(configs_dir):
    assert {p.name for p in configs_dir.glob("*.toml")} >= set(SHIPPED)


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_config_loads_and_builds(configs_dir, name):
    study = load_config(configs_dir / name)
    assert study.description
    assert (study.sim.t0, study.sim.t1) == (0.0, 35.0)
    loop = study.loop
    assert isinstance(loop, ClosedLoop)
    assert isinstance(loop.learner, learning.ActorCritic)
    expected = controllers.TimeVaryingRISE if "tv_rise" in name else controllers.RISE
    assert isinstance(loop.controller, expected)
    # load_config is read_raw + build_study, and the study keeps the resolved raw config.
    raw = read_raw(configs_dir / name)
    assert study.raw == raw
    again = build_study(raw).loop
    for a, b in zip(jax.tree.leaves(loop), jax.tree.leaves(again), strict=True):
        np.testing.assert_array_equal(a, b)


def test_tv_rise_inherits_learner_and_swaps_controller(configs_dir):
    rise = load_config(configs_dir / "arm_rise.toml")
    tv = load_config(configs_dir / "arm_tv_rise.toml")
    assert rise.raw["learner"] == tv.raw["learner"]
    assert isinstance(rise.loop.controller, controllers.RISE)
    assert isinstance(tv.loop.controller, controllers.TimeVaryingRISE)
    assert tv.loop.controller.alpha_argument == "integral"
    # Only the controller (replaced, not merged: its kind changed) and the description differ.
    changed = {p.split(".")[0] for p in diff_paths(rise.raw, tv.raw)}
    assert changed == {"controller", "description"}
    raw = read_raw(configs_dir / "arm_tv_rise.toml")
    assert raw["controller"]["kind"] == "tv_rise"
    assert "ks" not in raw["controller"] and "alpha" not in raw["controller"]
    assert "extends" not in raw


@pytest.mark.parametrize(
    "default, printed, extra",
    [
        ("arm_rise.toml", "arm_rise_printed.toml", set()),
        ("arm_tv_rise.toml", "arm_tv_rise_printed.toml", {"controller.alpha_argument"}),
    ],
)
def test_printed_variants_differ_exactly_in_the_printed_readings(
    configs_dir, default, printed, extra
):
    a = load_config(configs_dir / default)
    b = load_config(configs_dir / printed)
    expected = {"description", "error_system.a1.1.1", "learner.actor_factor"} | extra
    assert diff_paths(a.raw, b.raw) == expected
    assert a.loop.error_system.a1[1, 1] == 10.4 and b.loop.error_system.a1[1, 1] == 10.6
    assert a.loop.learner.actor_factor == 1.0 and b.loop.learner.actor_factor == 0.5
    if extra:
        assert a.loop.controller.alpha_argument == "integral"
        assert b.loop.controller.alpha_argument == "error"


# --- bad configs --------------------------------------------------------------------------

# (id, config file, overrides, key the message starts with, words it must also mention).
# Shared with test_cli.py, which pushes the same cases through `robust-adp run`.
# fmt: off
BAD_OVERRIDES = [
    ("unknown-top-level-key", "arm_rise.toml", ["bogus=1"], "bogus", ["unknown key"]),
    ("study-key-is-gone", "arm_rise.toml", ["study='arm'"], "study", ["unknown key"]),
    ("unknown-key-in-table", "arm_rise.toml", ["controller.bogus=1"], "controller.bogus",
     ["unknown key", "ks"]),
    ("unknown-key-in-sim", "arm_rise.toml", ["sim.t2=1"], "sim.t2", ["unknown key"]),
    ("unknown-learner-kind", "arm_rise.toml", ["learner.kind='bogus'"], "learner.kind",
     ["bogus", "actor_critic"]),
    ("unknown-controller-kind", "arm_rise.toml", ["controller.kind='bogus'"],
     "controller.kind", ["bogus", "tv_rise"]),
    ("unknown-plant-kind", "arm_rise.toml", ["plant.kind='bogus'"], "plant.kind", []),
    ("unknown-basis", "arm_rise.toml", ["learner.basis='bogus'"], "learner.basis.kind",
     ["quadratic"]),
    ("unknown-solver", "arm_rise.toml", ["sim.solver='bogus'"], "sim.solver", ["tsit5"]),
    ("unknown-alpha-argument", "arm_tv_rise.toml", ["controller.alpha_argument='s'"],
     "controller.alpha_argument", ["integral"]),
    ("initial-q-length-3", "arm_rise.toml", ["initial.q=[0.5, 0.0, 0.0]"], "initial.q",
     ["(2,)", "(3,)"]),
    ("initial-unknown-key", "arm_rise.toml", ["initial.eta=[0.5, 0.0]"], "initial.eta",
     ["unknown key", "MechanicalState"]),
    ("Q-not-4x4", "arm_rise.toml", [f"learner.Q={EYE3}"], "learner.Q", ["4x4"]),
    ("Q-ragged", "arm_rise.toml", ["learner.Q=[[1.0, 0.0], [0.0]]"], "learner.Q",
     ["rectangular"]),
    ("R-3x3", "arm_rise.toml", [f"learner.R={EYE3}"], "learner.R", ["2x2"]),
    ("critic-weights0-length-7", "arm_rise.toml",
     ["learner.critic_weights0=[1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]"],
     "learner.critic_weights0", ["(8,)", "8 terms"]),
    ("all-weights-length-7", "arm_rise.toml",
     [f"learner.{k}=[1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]"
      for k in ("critic_weights0", "actor_weights0", "covariance0")],
     "learner.critic_weights0", ["8 terms"]),
    ("ideal-weights-length-7", "arm_rise.toml",
     ["metrics.ideal_weights=[1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]"], "metrics.ideal_weights",
     ["(8,)"]),
    ("error-components-out-of-range", "arm_rise.toml", ["metrics.error_components=[2]"],
     "metrics.error_components", ["2 components"]),
    ("a1-not-square", "arm_rise.toml", ["error_system.a1=[[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]"],
     "error_system.a1", ["square"]),
    ("a1-not-positive", "arm_rise.toml", ["error_system.a1=[[-1.0, 0.0], [0.0, 1.0]]"],
     "error_system.a1", ["positive"]),
    ("Q-not-symmetric", "arm_rise.toml", ["learner.Q.0.1=3"], "learner.Q", ["symmetric"]),
    ("Q-not-positive-definite", "arm_rise.toml", ["learner.Q.0.0=-40"], "learner.Q",
     ["positive definite"]),
    ("R-not-positive-definite", "arm_rise.toml", ["learner.R.1.1=0"], "learner.R",
     ["positive definite"]),
    ("R-negative-definite", "arm_rise.toml", ["learner.R=[[-1.0, 0.0], [0.0, -1.0]]"],
     "learner.R", ["positive definite"]),
    ("covariance0-negative", "arm_rise.toml", ["learner.covariance0.0=-1"],
     "learner.covariance0", ["positive"]),
    ("kc-negative", "arm_rise.toml", ["learner.kc=-800"], "learner.kc", ["positive", "-800"]),
    ("kc-zero", "arm_rise.toml", ["learner.kc=0"], "learner.kc", ["positive"]),
    ("ks-negative", "arm_rise.toml", ["controller.ks=-1"], "controller.ks",
     ["must be positive, got -1"]),
    ("ks-entry-negative", "arm_rise.toml", ["controller.ks.1=-210"], "controller.ks",
     ["positive"]),
    ("alpha-entry-zero", "arm_rise.toml", ["controller.alpha.0=0"], "controller.alpha",
     ["positive"]),
    ("beta-negative", "arm_rise.toml", ["controller.beta=-5"], "controller.beta", []),
    ("ka1-negative", "arm_rise.toml", ["learner.ka1=-0.02"], "learner.ka1", []),
    ("tv-gamma1-negative", "arm_tv_rise.toml", ["controller.gamma1=-0.96"],
     "controller.gamma1", []),
    ("tv-ks0-entry-negative", "arm_tv_rise.toml", ["controller.ks0.0=-200"],
     "controller.ks0", ["positive"]),
    ("ks-strings", "arm_rise.toml", ['controller.ks=["210", "210"]'], "controller.ks",
     ["number", "'210'"]),
    ("kc-bool", "arm_rise.toml", ["learner.kc=true"], "learner.kc", ["number", "True"]),
    ("subtract-initial-number", "arm_rise.toml", ["controller.subtract_initial=1"],
     "controller.subtract_initial", ["true or false"]),
    ("Q-on-not-a-list", "arm_rise.toml", ["learner.Q_on=3"], "learner.Q_on", ["list"]),
    ("ks-length-3", "arm_rise.toml", ["controller.ks=[210.0, 210.0, 210.0]"],
     "controller.ks", ["3 entries", "2"]),
    ("error-system-does-not-fit-plant", "arm_rise.toml",
     ["error_system={kind='kinematic', b_eta=0.5}"], "error_system",
     ["KinematicErrorSystem", "TwoLinkArm"]),
    ("model-of-another-plant", "arm_rise.toml",
     ["model={kind='surface_vessel', inertia=[[20.0, 0.0, 0.0], [0.0, 19.0, 0.72], "
      "[0.0, 0.72, 2.7]], damping=[[0.7, 1.3, 5.8], [0.9, 36.0, 3.0], [-0.1, -2.0, 2.0], "
      "[-0.1, -5.0, 3.0], [6.0, 4.0, 4.0]]}"], "model", ["SurfaceVessel", "TwoLinkArm"]),
    ("t1-nan", "arm_rise.toml", ["sim.t1=nan"], "sim.t1", ["finite"]),
    ("t1-NaN-not-toml", "arm_rise.toml", ["sim.t1=NaN"], "sim.t1", ["finite"]),
    ("kc-nan", "arm_rise.toml", ["learner.kc=nan"], "learner.kc", ["finite"]),
    ("t1-inf", "arm_rise.toml", ["sim.t1=inf"], "sim.t1", ["finite"]),
    ("kc-minus-inf", "arm_rise.toml", ["learner.kc=-inf"], "learner.kc", ["finite"]),
    ("Q-entry-nan", "arm_rise.toml", ["learner.Q.0.0=nan"], "learner.Q", ["finite"]),
    ("zeta-entry-inf", "arm_rise.toml", ["plant.zeta.0=inf"], "plant.zeta", ["finite"]),
    ("t1-not-a-number", "arm_rise.toml", ["sim.t1='soon'"], "sim.t1", ["number"]),
    ("t1-zero", "arm_rise.toml", ["sim.t1=0"], "sim.t1", []),
    ("t1-before-t0", "arm_rise.toml", ["sim.t0=40"], "sim.t1", ["greater than t0"]),
    ("t1-equals-t0", "arm_rise.toml", ["sim.t0=35"], "sim.t1", ["greater than t0"]),
    ("sample-dt-not-dividing", "arm_rise.toml", ["sim.sample_dt=0.3"], "sim.sample_dt",
     ["divide"]),
    ("output-dt-not-dividing", "arm_rise.toml", ["sim.output_dt=0.3"], "sim.output_dt",
     ["divide"]),
    ("fixed-step-without-dt", "arm_rise.toml", ["sim.adaptive=false"], "sim.dt", ["required"]),
    ("t1-overflows-the-grid", "arm_rise.toml", ["sim.t1=1e308"], "sim.sample_dt",
     ["inf grid points"]),
    ("grid-beyond-memory", "arm_rise.toml", ["sim.t1=1e6"], "sim.t1",
     ["1e+09 samples", "GiB"]),
    ("fixed-steps-beyond-max-steps", "arm_rise.toml",
     ["sim.adaptive=false", "sim.dt=1e-6"], "sim.max_steps", ["35000000"]),
    ("reset-without-phi", "arm_rise.toml", ["learner.covariance_policy='reset'"],
     "learner.covariance_policy.phi0", ["missing"]),
    ("reset-without-phi1", "arm_rise.toml",
     ["learner.covariance_policy={kind='reset', phi0=10}"],
     "learner.covariance_policy.phi1", ["missing"]),
    ("phi1-above-phi0", "arm_rise.toml",
     ["learner.covariance_policy={kind='reset', phi0=1, phi1=2}"],
     "learner.covariance_policy.phi1", ["phi0"]),
    ("phi1-equals-phi0", "arm_rise.toml",
     ["learner.covariance_policy={kind='reset', phi0=1, phi1=1}"],
     "learner.covariance_policy.phi1", ["phi0"]),
    ("Q-on-unknown-block", "arm_rise.toml", ["learner.Q_on=['e1', 'x']"], "learner.Q_on",
     ["'x'", "e1, s, q_ref"]),
    ("zeta-not-positive-definite", "arm_rise.toml", ["plant.zeta.2=-1"], "plant.zeta", []),
    ("set-without-equals", "arm_rise.toml", ["sim.t1"], "--set", ["sim.t1"]),
    ("set-index-out-of-range", "arm_rise.toml", ["learner.Q.9.0=1"], "--set", ["learner.Q"]),
    ("set-index-not-a-number", "arm_rise.toml", ["learner.Q.x.0=1"], "--set", ["learner.Q"]),
]
# fmt: on

BAD_OVERRIDE_PARAMS = [pytest.param(*case[1:], id=case[0]) for case in BAD_OVERRIDES]


def write_bad_file(case: str, directory):
    """A bad config file for `case`; returns (path, key the message starts with)."""
    if case == "nonexistent-file":
        return directory / "missing.toml", str(directory / "missing.toml")
    if case == "invalid-toml":
        path = directory / "invalid.toml"
        path.write_text('study = "arm"\nq = [1.0,\n')
        return path, str(path)
    if case == "extends-cycle":
        a, b = directory / "a.toml", directory / "b.toml"
        a.write_text('extends = "b.toml"\nstudy = "arm"\n')
        b.write_text('extends = "a.toml"\n')
        return a, str(a)
    if case == "extends-itself":
        path = directory / "self.toml"
        path.write_text('extends = "self.toml"\n')
        return path, str(path)
    if case == "extends-missing-parent":
        path = directory / "orphan.toml"
        path.write_text('extends = "nowhere.toml"\n')
        return path, str(directory / "nowhere.toml")
    if case == "extends-not-a-string":
        path = directory / "number.toml"
        path.write_text("extends = 3\n")
        return path, str(path)
    if case == "symlink-loop":
        path = directory / "loop.toml"
        path.symlink_to(path.name)
        return path, str(path)
    if case == "missing-table":
        path = directory / "empty.toml"
        path.write_text('description = "nothing else"\n')
        return path, "plant"
    raise KeyError(case)


BAD_FILES = [
    "nonexistent-file",
    "invalid-toml",
    "extends-cycle",
    "extends-itself",
    "extends-missing-parent",
    "extends-not-a-string",
    "missing-table",
    "symlink-loop",
]


@pytest.mark.parametrize("file, overrides, key, mentions", BAD_OVERRIDE_PARAMS)
def test_bad_override_raises_one_line_naming_the_key(configs_dir, file, overrides, key, mentions):
    with pytest.raises(ConfigError) as info:
        load_config(configs_dir / file, overrides)
    assert_one_line_naming(info.value, key, mentions)


@pytest.mark.parametrize("case", BAD_FILES)
def test_bad_file_raises_one_line_naming_the_file(tmp_path, case):
    path, key = write_bad_file(case, tmp_path)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert_one_line_naming(info.value, key)


def test_cycle_message_says_cycle(tmp_path):
    path, _ = write_bad_file("extends-cycle", tmp_path)
    with pytest.raises(ConfigError, match="cycle"):
        read_raw(path)


def test_config_error_is_a_value_error():
    assert issubclass(ConfigError, ValueError)


def test_validation_error_is_not_chained(configs_dir):
    """`from None`: the pydantic traceback stays out of the way."""
    with pytest.raises(ConfigError) as info:
        load_config(configs_dir / "arm_rise.toml", ["learner.kc=-1"])
    assert info.value.__cause__ is None and info.value.__suppress_context__


# Once-found bugs, kept as regression tests.


@pytest.mark.parametrize("beta", ["[-5.0, 5.0]", "[0.0, 0.0]"])
def test_beta_vector_must_be_positive(configs_dir, beta):
    with pytest.raises(ConfigError) as info:
        load_config(configs_dir / "arm_rise.toml", [f"controller.beta={beta}"])
    assert_one_line_naming(info.value, "controller.beta")


@pytest.mark.parametrize(
    "override, key",
    [
        ("controller.beta=-5", "controller.beta:"),
        ("learner.covariance0.0=nan", "learner.covariance0"),
    ],
)
def test_union_keys_are_clean(configs_dir, override, key):
    with pytest.raises(ConfigError) as info:
        load_config(configs_dir / "arm_rise.toml", [override])
    message = str(info.value)
    assert message.startswith(key)
    assert "constrained-float" not in message and "list[" not in message


def test_override_through_a_scalar_is_a_config_error(configs_dir):
    with pytest.raises(ConfigError) as info:
        load_config(configs_dir / "arm_rise.toml", ["sim.t1.x=1"])
    assert_one_line_naming(info.value, "--set", ["sim.t1"])


@pytest.mark.parametrize("case", ["not-utf8", "extends-a-directory"])
def test_unreadable_file_is_a_config_error(tmp_path, case):
    path = tmp_path / "bad.toml"
    if case == "not-utf8":
        path.write_bytes(b'study = "arm"\n# \xff\xfe\n')
    else:
        (tmp_path / "parent").mkdir()
        path.write_text('extends = "parent"\n')
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert "\n" not in str(info.value)


# --- overrides ----------------------------------------------------------------------------


def test_override_sets_a_float(configs_dir):
    study = load_config(configs_dir / "arm_rise.toml", ["sim.t1=60"])
    assert study.sim.t1 == 60.0
    assert isinstance(study.sim.t1, float)


def test_override_list_index(configs_dir):
    study = load_config(configs_dir / "arm_rise.toml", ["learner.Q.0.1=3", "learner.Q.1.0=3"])
    expected = ARM_Q.copy()
    expected[0, 1] = expected[1, 0] = 3.0
    np.testing.assert_array_equal(study.loop.learner.Q, expected)
    study = load_config(configs_dir / "arm_rise.toml", ["initial.q.1=-0.25"])
    np.testing.assert_array_equal(study.loop.initial.q, [0.5, -0.25])


def test_override_whole_array_string_and_bool(configs_dir):
    study = load_config(
        configs_dir / "arm_rise.toml",
        [
            "controller.beta=[4.0, 6.0]",
            "sim.solver=dopri5",  # not TOML: taken as a bare string
            "sim.adaptive=false",
            "sim.dt=1e-3",
            'description="a b = c"',  # only the first '=' splits
        ],
    )
    np.testing.assert_array_equal(study.loop.controller.beta, [4.0, 6.0])
    assert study.sim.solver == "dopri5"
    assert study.sim.adaptive is False and study.sim.dt == 1e-3
    assert study.description == "a b = c"


def test_override_later_wins_and_creates_tables(configs_dir):
    study = load_config(
        configs_dir / "arm_rise.toml",
        [
            "sim.t1=10",
            "sim.t1=20",
            "model.kind='two_link_arm'",
            "model.zeta=[6.0, 1.0, 1.0, 1.2, 9.81]",
        ],
    )
    assert study.sim.t1 == 20.0
    assert study.loop.model is not study.loop.plant and study.loop.model.zeta[0] == 6.0
    assert study.loop.plant.zeta[0] == 5.0


def test_model_defaults_to_the_plant(configs_dir):
    loop = load_config(configs_dir / "arm_rise.toml").loop
    assert loop.model is loop.plant


def test_override_does_not_mutate_raw(configs_dir):
    raw = read_raw(configs_dir / "arm_rise.toml")
    updated = apply_overrides(raw, ["sim.t1=60", "learner.Q.0.1=3"])
    assert raw["sim"]["t1"] == 35.0 and raw["learner"]["Q"][0][1] == 2.0
    assert updated["sim"]["t1"] == 60 and updated["learner"]["Q"][0][1] == 3


def test_override_without_equals_errors(configs_dir):
    with pytest.raises(ConfigError, match="expected dotted.key=value") as info:
        apply_overrides(read_raw(configs_dir / "arm_rise.toml"), ["sim.t1"])
    assert "\n" not in str(info.value)
    with pytest.raises(ConfigError):
        load_config(configs_dir / "arm_rise.toml", ["sim.t1=1", "learner"])


def test_nan_override_parses_to_nan():
    raw = apply_overrides({"a": {"b": 1.0}}, ["a.b=nan", "a.c=NaN", "a.d=inf"])
    assert math.isnan(raw["a"]["b"]) and math.isnan(raw["a"]["c"])
    assert raw["a"]["d"] == math.inf


@pytest.mark.parametrize(
    "overrides, family, kind",
    [
        (["controller.kind=none"], "controller", controllers.NoRobustControl),
        (["controller.kind='none'"], "controller", controllers.NoRobustControl),
        (["learner.kind=none"], "learner", learning.NoLearner),
        (
            [
                "controller.kind=tv_rise",
                "controller.ks0=[200.0, 200.0]",
                "controller.gamma1=0.96",
                "controller.delta1=0.05",
                "controller.alpha0=[5.0, 80.0]",
                "controller.gamma2=1.6",
                "controller.delta2=2.81",
                "controller.beta=5.0",
            ],
            "controller",
            controllers.TimeVaryingRISE,
        ),
    ],
)
def test_set_kind_replaces_the_table(configs_dir, overrides, family, kind):
    """A `--set` that changes a table's kind drops the old kind's keys (`ks` would be an unknown
    key of `none`); keys set after it fill the new table."""
    study = load_config(configs_dir / "arm_rise.toml", overrides)
    assert isinstance(getattr(study.loop, family), kind)
    assert "ks" not in study.raw["controller"] or family != "controller"


def test_set_same_kind_keeps_the_table(configs_dir):
    study = load_config(configs_dir / "arm_rise.toml", ["controller.kind=rise"])
    np.testing.assert_array_equal(study.loop.controller.ks, [210.0, 210.0])


# --- extends ------------------------------------------------------------------------------


def test_extends_merges_tables_and_resolves_absolute_parent(configs_dir, tmp_path):
    child = tmp_path / "child.toml"
    child.write_text(
        f'extends = "{(configs_dir / "arm_rise.toml").as_posix()}"\n'
        "[sim]\nt1 = 5.0\n"
        "[learner]\nkc = 400.0\n"
    )
    study = load_config(child)
    base = load_config(configs_dir / "arm_rise.toml")
    assert study.sim.t1 == 5.0 and study.loop.learner.kc == 400.0
    assert diff_paths(base.raw, study.raw) == {"sim.t1", "learner.kc"}


def test_extends_kind_change_replaces_table(configs_dir, tmp_path):
    (tmp_path / "base.toml").write_text((configs_dir / "arm_rise.toml").read_text())
    child = tmp_path / "child.toml"
    child.write_text('extends = "base.toml"\n[controller]\nkind = "none"\n')
    assert isinstance(load_config(child).loop.controller, controllers.NoRobustControl)
    # Same kind: merged, so the parent's other keys survive.
    child.write_text('extends = "base.toml"\n[controller]\nkind = "rise"\nbeta = 7.0\n')
    controller = load_config(child).loop.controller
    assert controller.beta == 7.0
    np.testing.assert_array_equal(controller.ks, [210.0, 210.0])


def test_extends_chain_of_three(configs_dir, tmp_path):
    child = tmp_path / "grandchild.toml"
    child.write_text(
        f'extends = "{(configs_dir / "arm_tv_rise_printed.toml").as_posix()}"\n'
        "[controller]\ngamma1 = 0.5\n"
    )
    loop = load_config(child).loop
    assert loop.controller.gamma1 == 0.5
    assert loop.controller.alpha_argument == "error"  # from the printed child
    assert loop.learner.actor_factor == 0.5
    assert loop.learner.kc == 800.0  # from arm_rise.toml


# --- builder ------------------------------------------------------------------------------


def test_builder_weights_and_covariance(configs_dir):
    study = load_config(configs_dir / "arm_rise.toml")
    learner = study.loop.learner
    np.testing.assert_array_equal(learner.Q, ARM_Q)
    assert learner.Q_on == ("e1", "s")
    np.testing.assert_array_equal(learner.R, 0.25 * np.eye(2))
    # The diagonal is kept as written; the learner's initial state is the matrix.
    np.testing.assert_array_equal(learner.covariance0, ARM_COVARIANCE0)
    np.testing.assert_array_equal(learner.init().covariance, np.diag(ARM_COVARIANCE0))
    assert isinstance(learner.covariance_policy, learning.NoCovarianceReset)
    assert isinstance(learner.basis, learning.ThesisArmBasis)
    np.testing.assert_array_equal(study.metrics.ideal_weights, [2, -4, 3, 2.5, 1, 1, 1, 0.5])


def test_builder_arrays_are_float64(configs_dir):
    loop = load_config(configs_dir / "arm_tv_rise.toml").loop
    leaves = jax.tree.leaves(eqx.filter(loop, eqx.is_array))
    assert leaves
    for leaf in leaves:
        assert isinstance(leaf, jax.Array)
        if jnp.issubdtype(leaf.dtype, jnp.inexact):
            assert leaf.dtype == jnp.float64, leaf
    assert loop.learner.Q.dtype == jnp.float64
    assert loop.initial.q.dtype == jnp.float64


def test_builder_controllers(configs_dir):
    rise = load_config(configs_dir / "arm_rise.toml").loop.controller
    assert float(rise.beta) == 5.0  # a scalar sign gain acts on every channel
    np.testing.assert_array_equal(rise.ks, [210.0, 210.0])
    assert rise.subtract_initial is True
    tv = load_config(configs_dir / "arm_tv_rise.toml").loop.controller
    tv_printed = load_config(configs_dir / "arm_tv_rise_printed.toml").loop.controller
    assert tv.alpha_argument == "integral"
    assert tv_printed.alpha_argument == "error"
    printed = load_config(configs_dir / "arm_rise_printed.toml").loop
    assert float(printed.learner.actor_factor) == 0.5
    assert float(printed.error_system.a1[1, 1]) == 10.6


def test_builder_options(configs_dir):
    study = load_config(
        configs_dir / "arm_rise.toml",
        [
            "learner.Q_on=['s']",
            "learner.Q=[[2.0, 0.5], [0.5, 3.0]]",
            f"learner.covariance0={np.diag(np.arange(1.0, 9.0)).tolist()}",
            "learner.covariance_policy={kind='reset', phi0=100, phi1=1}",
        ],
    )
    learner = study.loop.learner
    assert learner.Q_on == ("s",)
    np.testing.assert_array_equal(learner.covariance0, np.diag(np.arange(1.0, 9.0)))
    assert isinstance(learner.covariance_policy, learning.CovarianceReset)
    assert float(learner.covariance_policy.phi0) == 100.0


def test_q_on_selects_the_named_blocks_of_x(configs_dir):
    """The learner's state cost is `X_w' Q X_w` with `X_w` the blocks `Q_on` of `X`, checked
    against the explicit block-diagonal `Q_T = blkdiag(Q, 0)` of (3.15)."""
    loop = load_config(configs_dir / "arm_rise.toml", ["learner.Q_on=['s', 'e1']"]).loop
    q = np.asarray(loop.learner.Q)
    x = np.array([0.3, -0.2, 0.5, 0.1, 0.7, -1.1])
    order = [2, 3, 0, 1]  # s then e1
    q_t = np.zeros((6, 6))
    q_t[np.ix_(order, order)] = q
    signals = loop.error_system(loop.model, loop.initial, loop.reference, loop.reference.init())
    signals = eqx.tree_at(lambda s: s.state, signals, jnp.asarray(x))
    weighted = loop.learner.weighted_state(signals)
    np.testing.assert_allclose(weighted @ q @ weighted, x @ q_t @ x, rtol=1e-14)


def test_no_learner_no_controller_builds(configs_dir, tmp_path):
    child = tmp_path / "bare.toml"
    child.write_text(
        f'extends = "{(configs_dir / "arm_rise.toml").as_posix()}"\n'
        '[learner]\nkind = "none"\n[controller]\nkind = "none"\n'
        '[probing]\nkind = "none"\n[disturbance]\nkind = "zero"\n'
    )
    loop = load_config(child).loop
    assert isinstance(loop.learner, learning.NoLearner)
    assert isinstance(loop.controller, controllers.NoRobustControl)


def test_kinds_lists_every_registry_entry_with_its_constructor_keys():
    from robust_adp.app.config import REGISTRIES, kinds

    tables = kinds()
    assert {"controller", "learner.basis", "learner.covariance_policy", "observer.gain"} <= set(
        tables
    )
    for base, registry in REGISTRIES.items():
        assert any(set(entries) == set(registry) for entries in tables.values()), base
    rise = tables["controller"]["rise"]
    assert list(rise) == ["ks", "alpha", "beta", "subtract_initial", "sign_width"]
    assert rise["subtract_initial"] == "true or false (default True)"
    assert tables["learner"]["actor_critic"]["basis"].startswith("a table")
    # The settings tables, under no kind: every field of SimulationSettings and MetricSettings.
    from robust_adp import MetricSettings, SimulationSettings

    assert set(tables["sim"][""]) == {f.name for f in dataclasses.fields(SimulationSettings)}
    assert set(tables["metrics"][""]) == {f.name for f in dataclasses.fields(MetricSettings)}


def test_every_key_of_every_kind_says_what_it_means():
    """`robust-adp kinds` reads each key's meaning from its Module's docstring: every key
    of every shipped kind has one, so none is left as a bare type."""
    from robust_adp.app.config import key_meanings, kinds

    meanings = key_meanings()
    missing = [
        f"{table}/{kind or '-'}/{key}"
        for table, entries in kinds().items()
        for kind, keys in entries.items()
        for key in keys
        if not meanings[table][kind].get(key)
    ]
    assert not missing, missing
    assert meanings["controller"]["pd"]["kp"] == "proportional gain (N m / rad)."
    assert meanings["sim"][""]["t0"] == "the start (0 s)."


def test_argument_texts_read_every_form_of_bullet():
    from robust_adp.app.config._docstrings import argument_texts

    class Documented:
        """Summary.

        **Arguments:**

        - `gain`: a gain, in N/m,
          over two lines.
        - `kc`, `ka1`: learning gains.
        - `t1`: the end time, in s; `t0`: the start.
        - `adaptive`: step control with `rtol`.

        Thesis: eq. (1.1); `after` is not an argument.
        """

    assert argument_texts(Documented) == {
        "gain": "a gain, in N/m, over two lines.",
        "kc": "kc, ka1: learning gains.",
        "ka1": "kc, ka1: learning gains.",
        "t1": "the end time, in s",
        "t0": "the start.",
        "adaptive": "step control with rtol.",
        "rtol": "adaptive: step control with rtol.",
    }


def test_simulation_settings_become_simulates_options():
    """Each `[sim]` key reaches `simulate` as the object or value it names (none at its
    default here, so a key read in place of another shows)."""
    import diffrax as dfx

    from robust_adp import SimulationSettings

    sim = SimulationSettings(t1=2.5, t0=0.5, solver="heun", rtol=3e-6, atol=4e-8, dt=1e-3,
                             max_steps=777, max_events=5, sample_dt=0.01,
                             output_dt=0.1)  # fmt: skip
    options = sim.simulate_options()
    assert isinstance(options.pop("solver"), dfx.Heun)
    controller = options.pop("stepsize_controller")
    assert isinstance(controller, dfx.PIDController)
    assert (controller.rtol, controller.atol) == (3e-6, 4e-8)
    assert options == dict(t0=0.5, dt0=1e-3, max_steps=777, max_events=5, sample_dt=0.01,
                           output_dt=0.1)  # fmt: skip
    fixed = SimulationSettings(t1=2.5, t0=0.5, adaptive=False, dt=0.25).simulate_options()
    assert isinstance(fixed["stepsize_controller"], dfx.ConstantStepSize) and fixed["dt0"] == 0.25
    assert sim.without_reverse_mode() == sim
    unrolled = SimulationSettings(t1=1.0).without_reverse_mode()
    assert unrolled.solver == "tsit5_unrolled" and unrolled.t1 == 1.0


def test_an_override_one_past_the_end_of_a_list_is_one_line():
    from robust_adp.app.config._load import apply_overrides

    raw = {"learner": {"Q": [1.0, 2.0]}}
    assert apply_overrides(raw, ["learner.Q.1=5"])["learner"]["Q"] == [1.0, 5.0]
    with pytest.raises(ConfigError, match=r"2 is not a valid index \(the list has 2 entries\)"):
        apply_overrides(raw, ["learner.Q.2=5"])
    nested = {"learner": {"Q": [[1.0], [2.0], [3.0]]}}
    with pytest.raises(ConfigError, match=r"learner.Q.3 is not a valid index \(the list has 3"):
        apply_overrides(nested, ["learner.Q.3.0=5"])
