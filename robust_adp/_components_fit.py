"""Whether a closed loop's components fit together, checked before anything is integrated.

Each component is evaluated abstractly (`jax.eval_shape`) on what the one before it produces,
so a plant, error system, controller, learner or observer that does not fit the rest is named
with the shapes involved, instead of failing somewhere inside a traced vector field.
"""

import dataclasses
import re

import equinox as eqx
import jax
import numpy as np

from .controllers import AbstractFeedbackController


def _name(component) -> str:
    return type(component).__name__


def _fields(component) -> set[str]:
    return {f.name for f in dataclasses.fields(component)}


def _abstract(field: str, component, context: str, fn, *args):
    """`jax.eval_shape(fn, *args)`; a failure names `field` (and the component's own field
    where its message starts with one) and the `context` it did not fit."""
    try:
        return jax.eval_shape(fn, *args)
    except (ValueError, TypeError, AttributeError, IndexError, KeyError) as error:
        lines = str(error).strip().splitlines()
        message = lines[0] if lines else type(error).__name__
        own = re.match(r"^(\w+): ", message)
        if own and own.group(1) in _fields(component):
            raise ValueError(f"{field}.{message} ({_name(component)} {context})") from None
        raise ValueError(
            f"{field} ({_name(component)}) does not fit {context}: {message}"
        ) from None


def _check_gain_lengths(loop, feedback) -> None:
    """A per-channel gain vector of a feedback controller has one entry per feedback channel."""
    controller = loop.controller
    for name in sorted(_fields(controller)):
        value = getattr(controller, name)
        if eqx.is_array(value) and value.ndim == 1 and value.shape != feedback.shape:
            raise ValueError(
                f"controller.{name}: has {value.shape[0]} entries, the feedback of "
                f"{_name(loop.error_system)} has {feedback.shape[0]}"
            )


def _check_state(name: str, plant, state) -> None:
    """`plant.check_state(state)`, its message naming the plant: `name` (`plant`, `model`)
    and its type, except where the plant's message names the initial state's key."""
    try:
        plant.check_state(state)
    except ValueError as error:
        lines = str(error).strip().splitlines()
        message = lines[0] if lines else type(error).__name__
        if name == "plant" and message.startswith("initial"):
            raise ValueError(message) from None
        raise ValueError(f"{name} ({_name(plant)}): {message}") from None


def check_initial_state(initial, plant, model=None) -> None:
    """Raise `ValueError` where `plant`, or `model` (None: not checked), refuses the initial
    state `initial` (`AbstractPlant.check_state`: its structure and shapes, and what the plant
    checks of itself there, such as an inertia matrix `M(q0)` that is not positive definite),
    or where the model's state is not the plant's."""
    if plant is not None:
        _check_state("plant", plant, initial)
    if model is None:
        return
    if plant is not None and type(model).state_type is not type(plant).state_type:
        raise ValueError(
            f"model: a {_name(model)} cannot be the nominal model of a {_name(plant)} "
            "(their states differ)"
        )
    _check_state("model", model, initial)


def check_components(loop) -> None:
    """Raise `ValueError` naming the components of `loop` that do not fit together."""
    plant, model, error_system, reference = (
        loop.plant,
        loop.model,
        loop.error_system,
        loop.reference,
    )
    check_initial_state(loop.initial, plant, None if model is plant else model)
    reference_state = _abstract("reference", reference, "", reference.init)
    signals = _abstract(
        "error_system",
        error_system,
        f"plant ({_name(model)}) and reference ({_name(reference)})",
        lambda x, z: error_system(model, x, reference, z),
        loop.initial,
        reference_state,
    )
    feedback, state_dim = signals.feedback, signals.state.shape[0]
    inputs = signals.input_matrix.shape[1]

    controller = loop.controller
    if isinstance(controller, AbstractFeedbackController):
        _check_gain_lengths(loop, feedback)
    context = f"the feedback of shape {feedback.shape} and the model ({_name(model)})"

    controller_state = _abstract(
        "controller",
        controller,
        context,
        lambda x, z, s: controller.initial_state(loop.controller_inputs(x, z, s)),
        loop.initial,
        reference_state,
        feedback,
    )
    robust, _ = _abstract(
        "controller",
        controller,
        context,
        lambda x, z, s, c: controller.control(0.0, loop.controller_inputs(x, z, s), c),
        loop.initial,
        reference_state,
        feedback,
        controller_state,
    )
    if robust.shape not in ((), feedback.shape):
        raise ValueError(f"controller ({_name(controller)}): gives a term of shape {robust.shape}")

    learner = loop.learner
    context = f"{_name(error_system)}'s X of size {state_dim} and {inputs} inputs"
    learner_state = _abstract("learner", learner, context, learner.init)
    output = _abstract("learner", learner, context, learner, signals, learner_state)
    if output.control.shape != (inputs,):
        raise ValueError(
            f"learner ({_name(learner)}): gives a control of shape {output.control.shape}"
        )

    observer = loop.observer
    context = f"{_name(error_system)}'s X of size {state_dim}"
    observer_state = _abstract("observer", observer, context, observer.init, signals)
    estimate = _abstract("observer", observer, context, observer.estimate, signals, observer_state)
    channels = signals.disturbance_matrix.shape[1]
    if estimate.shape != (channels,):
        raise ValueError(
            f"observer ({_name(observer)}): estimates {estimate.shape} for {channels} "
            f"disturbance channels of {_name(error_system)}"
        )

    plant_input = signals.feedforward.shape
    disturbance, probing = loop.disturbance, loop.probing
    values = {
        "disturbance": (disturbance, lambda x: disturbance(0.0, x), (loop.initial,)),
        "probing": (probing, lambda: probing(0.0), ()),
    }
    for name, (component, fn, args) in values.items():
        context = f"plant ({_name(plant)})"
        shape = _abstract(name, component, context, fn, *args).shape
        try:
            fits = np.broadcast_shapes(shape, plant_input) == plant_input
        except ValueError:
            fits = False
        if not fits:
            raise ValueError(
                f"{name} ({_name(component)}): has shape {shape}, the plant input {plant_input}"
            )
    _abstract("loop", loop, "", lambda: loop.vector_field(0.0, loop.init()))
