"""What each component's signals are, for the trajectory dataset's attributes and the figures.

One function per component family, dispatched on the component's class
(`functools.singledispatch`): the family's generic entries for a class nobody registered, and
the shipped components' own. A user component declares its own with the function's
`register` decorator:

```python
from robust_adp.app.observables import Observable, plant_observables


@plant_observables.register
def _(plant: MyArm):
    return mechanical_observables(Observable("joint angle", "rad", ("shoulder", "elbow")))
```

The keys are the fields of the component's state (`"state.q"`) and its signals: a plant's
`"input"` and `"disturbance"`, an error system's `"tracking_error"`, `"feedback"`,
`"lumped_uncertainty"` and the blocks of `X` (`"state.e1"`), a controller's `"term"`, an
observer's `"estimate"`, a learner's `"bellman_error"`. A key left out gets generic labels.
"""

import functools
from collections.abc import Mapping

from ... import controllers, error_systems, learning, observers, plants, references
from ._observable import VESSEL_AXIS, WEIGHT, Dimension, Observable, joint, per_second, times_second

# The generalised force that does work on a coordinate of each unit.
_FORCE_UNITS = {"rad": "N m", "m": "N"}


def mechanical_observables(coordinates: Observable, names=None) -> dict[str, Observable]:
    """The observables of a mechanical plant from those of its coordinates `q`: the
    velocities `dq` (`d` before each label, units per second), the generalised forces `tau`
    and the disturbance `d` (N m on an angle in rad, N on a length in m), all on the
    coordinates' dimension (`joint`, labelled as `q`, where they declare none). `names`: the
    long names of `dq`, `tau` and `d`."""
    if coordinates.dimension is None:
        coordinates = coordinates._replace(dimension=joint(coordinates))
    velocity, force, disturbance = names or (
        "generalised velocity",
        "generalised force",
        "disturbance force",
    )
    units = coordinates.units
    forces = (
        tuple(_FORCE_UNITS.get(u) for u in units)
        if isinstance(units, tuple)
        else _FORCE_UNITS.get(units)
    )
    return {
        "state.q": coordinates,
        "state.dq": coordinates.derived(velocity, "d{}", per_second(units)),
        "input": Observable(force, forces, "tau", dimension=coordinates.dimension),
        "disturbance": Observable(disturbance, forces, "d", dimension=coordinates.dimension),
    }


# --- plants -------------------------------------------------------------------------------


@functools.singledispatch
def plant_observables(plant) -> dict[str, Observable]:
    """What the plant's signals are: `"state"` (a plain array state) or `"state.<field>"`
    (each field of a state Module), `"input"` and `"disturbance"`."""
    return {
        "input": Observable("plant input", None, "tau"),
        "disturbance": Observable("disturbance", None, "d"),
    }


@plant_observables.register
def _(plant: plants.AbstractEulerLagrangePlant):
    return mechanical_observables(Observable("generalised coordinate", None, "q"))


@plant_observables.register
def _(plant: plants.EulerLagrangeSystem):
    labels = "q" if plant.labels is None else plant.labels
    return mechanical_observables(Observable("generalised coordinate", plant.units, labels))


@plant_observables.register
def _(plant: plants.TwoLinkArm):
    return mechanical_observables(
        Observable("joint angle", "rad", ("q1", "q2")),
        ("joint rate", "joint torque", "disturbance torque"),
    )


@plant_observables.register
def _(plant: plants.SurfaceVessel):
    forces = ("N", "N", "N m")  # surge force, sway force, yaw moment
    axis = VESSEL_AXIS
    return {
        "state.eta": Observable(
            "earth-frame pose", ("m", "m", "rad"), ("x", "y", "psi"), dimension=axis
        ),
        "state.nu": Observable(
            "body-frame velocity", ("m/s", "m/s", "rad/s"), ("u", "v", "r"), dimension=axis
        ),
        "input": Observable("thrust", forces, ("tau_u", "tau_v", "tau_r"), dimension=axis),
        "disturbance": Observable(
            "disturbance Delta", forces, ("Delta_u", "Delta_v", "Delta_r"), dimension=axis
        ),
    }


@plant_observables.register
def _(plant: plants.ControlAffineSystem):
    state = Dimension("state_component", "component of the state x", "x")
    inputs = Dimension("input_channel", "channel of the input u", "u")
    return {
        "state": Observable("state", None, "x", dimension=state),
        "input": Observable("input", None, "u", dimension=inputs),
        "disturbance": Observable("input disturbance", None, "d", dimension=inputs),
    }


# --- references ---------------------------------------------------------------------------


def reference_position(tracked: Observable | None) -> Observable:
    """The reference for the plant coordinate `tracked`: `q1` is followed by `q1_ref`."""
    if tracked is None:
        return Observable("reference position", None, "r")
    return tracked.derived(f"reference {tracked.long_name}", "{}_ref")


@functools.singledispatch
def reference_observables(reference, tracked: Observable | None) -> dict[str, Observable]:
    """What the generator state (`"state"`) and the reference position (`"position"`) are,
    given the plant coordinate the position is compared with (`tracked`; None where there is
    none)."""
    return {
        "state": Observable("reference generator state", None, "z"),
        "position": reference_position(tracked),
    }


@reference_observables.register
def _(reference: references.FunctionReference, tracked):
    return {
        "state": Observable("reference clock", "s", ("t",)),
        "position": reference_position(tracked),
    }


@reference_observables.register
def _(reference: references.LinearExosystem, tracked):
    position = reference_position(tracked)
    if tracked is None:
        return {"state": Observable("exosystem state", None, "z"), "position": position}
    return {"state": position, "position": position}  # the state is the position


# --- error systems ------------------------------------------------------------------------


@functools.singledispatch
def error_system_observables(
    error_system, plant: Mapping[str, Observable], reference: Mapping[str, Observable]
) -> dict[str, Observable]:
    """What the error signals are: `"tracking_error"`, `"feedback"`, `"lumped_uncertainty"`
    and `"state.<block>"` for each block of `X` named in `ErrorSignals.state_blocks`, from the
    plant's and the reference's observables."""
    return {
        "tracking_error": Observable("tracking error", None, "e"),
        "feedback": Observable("feedback error", None, "s"),
        "lumped_uncertainty": Observable("lumped uncertainty", None, "f"),
    }


@error_system_observables.register
def _(error_system: error_systems.RegulationErrorSystem, plant, reference):
    x = plant["state"]
    return {
        "tracking_error": x.derived(
            f"{x.long_name} (regulated to zero)", sign_convention="e = x (the plant state)"
        ),
        "feedback": Observable(
            "feedback (unused)", plant["input"].units, "s", dimension=plant["input"].dimension
        ),
        "lumped_uncertainty": plant["disturbance"],
        "state.x": x,
    }


@error_system_observables.register
def _(error_system: error_systems.KinematicErrorSystem, plant, reference):
    e_eta = plant["state.eta"].derived(
        "tracking error e_eta = eta - eta_d",
        "e_{}",
        sign_convention="e_eta = eta - eta_d (the pose minus the reference pose)",
    )
    e_nu = plant["state.nu"].derived(
        "velocity error e_nu = nu - nu_d",
        "e_{}",
        sign_convention="e_nu = nu - nu_d (the velocity minus the kinematic law's nu_d)",
    )
    return {
        "tracking_error": e_eta,
        "feedback": e_nu,
        "lumped_uncertainty": plant["disturbance"],
        "state.e_nu": e_nu,
        "state.e_eta": e_eta,
        "state.eta_d": reference["state"],
    }


@error_system_observables.register
def _(error_system: error_systems.SlidingVariableErrorSystem, plant, reference):
    q = plant["state.q"]
    e1 = q.derived(
        "tracking error e1 = q_ref - q",
        "e_{}",
        sign_convention=f"e1 = q_ref - q (the reference minus the {q.long_name})",
    )
    s = q.derived(
        "sliding variable s = e1' + a1 e1",
        "s_{}",
        plant["state.dq"].units,
        sign_convention="s = e1' + a1 e1, e1 = q_ref - q",
    )
    uncertainty = Observable(
        "uncertainty f + d", plant["input"].units, "f+d", dimension=plant["input"].dimension
    )
    return {
        "tracking_error": e1,
        "feedback": s,
        "lumped_uncertainty": uncertainty,
        "state.e1": e1,
        "state.s": s,
        "state.q_ref": reference["state"],
    }


# --- controllers --------------------------------------------------------------------------


def _input_term(plant, long_name: str, labels: str, **kwargs) -> Observable:
    inputs = plant["input"]
    return Observable(long_name, inputs.units, labels, dimension=inputs.dimension, **kwargs)


@functools.singledispatch
def controller_observables(
    controller, plant: Mapping[str, Observable], errors: Mapping[str, Observable]
) -> dict[str, Observable]:
    """What the term (`"term"`) and each field of the controller state (`"state.<field>"`)
    are, from the plant's and the error system's observables. A term that estimates the error
    system's lumped uncertainty (RISE) says so (`estimates="lumped_uncertainty"`), and the
    figures draw it against that."""
    return {"term": _input_term(plant, "robust term", "eps")}


@controller_observables.register
def _(controller: controllers.NoRobustControl, plant, errors):
    return {"term": _input_term(plant, "no robust term (zero)", "eps")}


@controller_observables.register
def _(controller: controllers.RISE, plant, errors):
    return {
        "term": _input_term(plant, "RISE estimate of f + d", "eps", estimates="lumped_uncertainty"),
        "state.rho": _input_term(plant, "RISE integral term rho", "rho"),
        "state.feedback0": errors["feedback"].derived("initial feedback error", "{}(0)"),
    }


@controller_observables.register
def _(controller: controllers.TimeVaryingRISE, plant, errors):
    feedback = errors["feedback"]
    return {
        "term": _input_term(
            plant, "time-varying RISE estimate of f + d", "eps", estimates="lumped_uncertainty"
        ),
        "state.rho": _input_term(plant, "RISE integral term rho", "rho"),
        "state.feedback_integral": feedback.derived(
            "integral of the feedback error", "int_{}", times_second(feedback.units)
        ),
        "state.feedback0": feedback.derived("initial feedback error", "{}(0)"),
    }


@controller_observables.register
def _(controller: controllers.ComputedTorque, plant, errors):
    return {"term": _input_term(plant, "computed torque", "tau_CT")}


@controller_observables.register
def _(controller: controllers.PD, plant, errors):
    return {"term": _input_term(plant, "PD law kp e + kd e'", "tau_PD")}


@controller_observables.register
def _(controller: controllers.PID, plant, errors):
    error = errors["tracking_error"]
    return {
        "term": _input_term(plant, "PID law kp e + ki int e + kd e'", "tau_PID"),
        "state.error_integral": error.derived(
            "integral of the joint error", "int_{}", times_second(error.units)
        ),
    }


@controller_observables.register
def _(controller: controllers.LQR, plant, errors):
    return {"term": _input_term(plant, "LQR law u_eq - K (x - x_eq)", "u_LQR")}


# --- learners -----------------------------------------------------------------------------


@functools.singledispatch
def learner_observables(learner, state_labels: tuple[str, ...]) -> dict[str, Observable]:
    """What each field of the learning state (`"state.<field>"`) and the Bellman error
    (`"bellman_error"`) are, given one label per component of the error system's state `X`
    (`state_labels`). The figures draw one figure per vector field of the learning state,
    named after the field."""
    return {"bellman_error": Observable("Bellman error", "1", "delta")}


@learner_observables.register
def _(learner: learning.NoLearner, state_labels):
    return {"bellman_error": Observable("Bellman error (no learner)", "1", "delta")}


@learner_observables.register
def _(learner: learning.ActorCritic, state_labels):
    # Each weight labelled by the basis term it multiplies, where the basis names them.
    terms = learner.basis.term_labels(state_labels)
    labels = "W" if terms is None else tuple(terms)
    weight = WEIGHT._replace(labels=labels)
    # Weights of a value function taken dimensionless, as the cost's weights Q and R are.
    return {
        "state.critic_weights": Observable("critic weights Wc", "1", labels, dimension=weight),
        "state.actor_weights": Observable("actor weights Wa", "1", labels, dimension=weight),
        "state.covariance": Observable("critic covariance lam", "1", labels, dimension=weight),
        "bellman_error": Observable("Bellman error delta", "1", "delta"),
    }


# --- observers ----------------------------------------------------------------------------


@functools.singledispatch
def observer_observables(observer, plant: Mapping[str, Observable]) -> dict[str, Observable]:
    """What the estimate (`"estimate"`) and each field of the observer state
    (`"state.<field>"`) are, from the plant's observables. An estimate of the plant's
    disturbance says so (`estimates="disturbance"`), and the figures draw it against that."""
    return {"estimate": plant["disturbance"].derived("disturbance estimate", "{}_hat")}


@observer_observables.register
def _(observer: observers.NoObserver, plant):
    return {"estimate": plant["disturbance"].derived("no estimate (zero)", "{}_hat")}


@observer_observables.register
def _(observer: observers.NonlinearDisturbanceObserver, plant):
    delta = plant["disturbance"]
    estimate = delta.derived("NDO estimate Delta_hat", "{}_hat")
    return {
        "estimate": estimate._replace(estimates="lumped_uncertainty"),
        "state.y": delta.derived("observer variable y = Delta_hat - P(X)", "y_{}"),
    }
