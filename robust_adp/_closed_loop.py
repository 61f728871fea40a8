import equinox as eqx
import jax
import jax.numpy as jnp

from ._abstract_closed_loop import AbstractClosedLoop, MetricIntegrands, Samples
from ._components_fit import check_components
from ._custom_types import Array, PyTree, ScalarLike
from ._linalg import left_inverse
from .controllers import AbstractRobustController, ControllerInputs, NoRobustControl
from .disturbances import AbstractDisturbance, ZeroDisturbance
from .error_systems import AbstractErrorSystem
from .learning import AbstractLearner, NoLearner
from .observers import AbstractObserver, NoObserver
from .plants import AbstractPlant
from .probing import AbstractProbingSignal, NoProbing
from .references import AbstractReference


class ClosedLoopState(eqx.Module):
    """The whole evolving state: one entry per component (None where it has none)."""

    plant: PyTree
    reference: Array
    controller: PyTree
    learner: PyTree
    observer: PyTree


class Signals(eqx.Module):
    """Algebraic signals of the loop at one instant (for metrics, figures and checks)."""

    tracking_error: Array
    plant_input: Array
    robust_term: Array
    lumped_uncertainty: Array
    control: Array
    disturbance_estimate: Array
    disturbance: Array
    bellman_error: Array
    state: Array


class ClosedLoop(AbstractClosedLoop):
    """A closed loop composed from components, with no model-specific maths.

    At each instant: the error system maps plant and reference states to the learner's
    model `X' = A(X) + B(X) u + G_d(X) Delta`; the learner gives `u_r`; the observer adds its
    compensation `d(X) Delta_hat`, so `u = u_r + d(X) Delta_hat`; the plant receives
    `tau = robust + feedforward + input_map u + n(t)`. For the arm that is `tau = eps - u + n`
    (3.29); for the vessel `tau = tau_ff + u` (4.11), (4.17). The observer is told every input
    the plant receives besides the feed-forward, in the learner's frame
    (`u + input_map^+ (robust + n)`), so what it estimates is the uncertainty alone and it
    neither cancels the probing nor undoes a robust term beside it.

    **Arguments:**

    - `plant`: the true plant.
    - `reference`: the reference generator.
    - `error_system`: maps plant and reference states to the learner's model.
    - `initial`: the plant's initial state (a parameter, so it can be swept).
    - `model`: the nominal plant the error system builds `A`, `B` from (default `plant`).
    - `disturbance`, `controller`, `learner`, `observer`, `probing`: the other components
      (default: none of each).

    The components are checked to fit together when the loop is built (shapes are traced
    abstractly, nothing is integrated); a mismatch raises `ValueError` naming the pair.
    """

    plant: AbstractPlant
    reference: AbstractReference
    error_system: AbstractErrorSystem
    initial: PyTree
    model: AbstractPlant
    disturbance: AbstractDisturbance
    controller: AbstractRobustController
    learner: AbstractLearner
    observer: AbstractObserver
    probing: AbstractProbingSignal

    def __init__(
        self,
        plant: AbstractPlant,
        reference: AbstractReference,
        error_system: AbstractErrorSystem,
        initial: PyTree,
        model: AbstractPlant | None = None,
        disturbance: AbstractDisturbance = ZeroDisturbance(),
        controller: AbstractRobustController = NoRobustControl(),
        learner: AbstractLearner = NoLearner(),
        observer: AbstractObserver = NoObserver(),
        probing: AbstractProbingSignal = NoProbing(),
    ):
        self.plant = plant
        self.reference = reference
        self.error_system = error_system
        self.initial = initial
        self.model = plant if model is None else model
        self.disturbance = disturbance
        self.controller = controller
        self.learner = learner
        self.observer = observer
        self.probing = probing

    def __check_init__(self):
        check_components(self)

    def controller_inputs(
        self, plant_state: PyTree, reference_state: Array, feedback: Array
    ) -> ControllerInputs:
        """What the controller sees at a plant and reference state."""
        return ControllerInputs(
            feedback=feedback,
            plant_state=plant_state,
            reference=self.reference.signals(reference_state),
            model=self.model,
        )

    def init(self) -> ClosedLoopState:
        reference_state = self.reference.init()
        signals = self.error_system(self.model, self.initial, self.reference, reference_state)
        inputs = self.controller_inputs(self.initial, reference_state, signals.feedback)
        return ClosedLoopState(
            plant=self.initial,
            reference=reference_state,
            controller=self.controller.initial_state(inputs),
            learner=self.learner.init(),
            observer=self.observer.init(signals),
        )

    def _evaluate(self, t: ScalarLike, state: ClosedLoopState):
        errors = self.error_system(self.model, state.plant, self.reference, state.reference)
        inputs = self.controller_inputs(state.plant, state.reference, errors.feedback)
        robust, d_controller = self.controller.control(t, inputs, state.controller)
        learned = self.learner(errors, state.learner)
        estimate = self.observer.estimate(errors, state.observer)
        control = learned.control + self.observer.compensation(errors, estimate)
        probing = self.probing(t)
        plant_input = robust + errors.feedforward + errors.input_map @ control + probing
        applied = control + left_inverse(errors.input_map) @ (robust + probing)
        d_observer = self.observer.vector_field(errors, applied, state.observer)
        disturbance = self.disturbance(t, state.plant)
        derivative = ClosedLoopState(
            plant=self.plant.vector_field(state.plant, plant_input, disturbance),
            reference=self.reference.vector_field(state.reference),
            controller=d_controller,
            learner=learned.state_derivative,
            observer=d_observer,
        )
        signals = Signals(
            tracking_error=errors.tracking_error,
            plant_input=plant_input,
            robust_term=robust,
            lumped_uncertainty=jnp.zeros(()),
            control=control,
            disturbance_estimate=estimate,
            disturbance=disturbance,
            bellman_error=learned.bellman_error,
            state=errors.state,
        )
        return derivative, signals, errors, applied

    def vector_field(self, t: ScalarLike, state: ClosedLoopState, args=None) -> ClosedLoopState:
        """The closed-loop right-hand side, in diffrax's `(t, y, args)` convention."""
        return self._evaluate(t, state)[0]

    def vector_field_with_integrands(self, t: ScalarLike, state: ClosedLoopState):
        """The vector field and the metrics' integrands `|e|^2`, `|tau|` per component, from
        one evaluation of the loop."""
        derivative, signals, _, _ = self._evaluate(t, state)
        integrands = MetricIntegrands(
            squared_tracking_error=signals.tracking_error**2,
            absolute_plant_input=jnp.abs(signals.plant_input),
        )
        return derivative, integrands

    def observed_uncertainty(self, t: ScalarLike, state: ClosedLoopState) -> Array:
        """The `Delta` the observer's model leaves unexplained along the true motion:
        `G_d^+ (X' - F(X) - G_u(X) u)`, with `X'` the exact rate of the error coordinates
        (a JVP of the error system along the plant's and reference's vector fields) and `u`
        every input the plant receives in the learner's frame. It is the disturbance for the
        vessel and the lumped `f + d` (3.6) for a sliding variable when the model is the plant,
        and includes any mismatch between model and plant when it is not (2.35)."""
        derivative, _, errors, applied = self._evaluate(t, state)
        return self._unexplained(state, derivative, errors, applied)

    def _unexplained(self, state, derivative, errors, applied) -> Array:
        def coordinates(plant_state, reference_state):
            return self.error_system(self.model, plant_state, self.reference, reference_state).state

        _, rate = jax.jvp(
            coordinates, (state.plant, state.reference), (derivative.plant, derivative.reference)
        )
        unexplained = rate - errors.drift - errors.input_matrix @ applied
        return left_inverse(errors.disturbance_matrix) @ unexplained

    def samples(self, t: ScalarLike, state: ClosedLoopState) -> Samples:
        derivative, signals, errors, applied = self._evaluate(t, state)
        if isinstance(self.observer, NoObserver):
            estimation_error = jnp.zeros_like(signals.disturbance_estimate)
        else:
            observed = self._unexplained(state, derivative, errors, applied)
            estimation_error = observed - signals.disturbance_estimate
        return Samples(
            tracking_error=signals.tracking_error,
            plant_input=signals.plant_input,
            estimation_error=estimation_error,
        )

    def signals(self, t: ScalarLike, state: ClosedLoopState) -> Signals:
        """All algebraic signals at `(t, state)`, with the true lumped uncertainty."""
        signals = self._evaluate(t, state)[1]
        lumped = self.error_system.lumped_uncertainty(
            self.plant, state.plant, self.reference, state.reference, signals.disturbance
        )
        return eqx.tree_at(lambda s: s.lumped_uncertainty, signals, lumped)

    @property
    def has_events(self) -> bool:
        return self.learner.has_events

    def event_condition(self, state: ClosedLoopState) -> Array:
        return self.learner.event_condition(state.learner)

    def apply_event(self, state: ClosedLoopState) -> ClosedLoopState:
        return eqx.tree_at(lambda s: s.learner, state, self.learner.apply_event(state.learner))

    def jump_times(self) -> Array:
        return self.probing.jump_times()
