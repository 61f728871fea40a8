"""From a validated config to components: the only place that knows both."""

import jax
import jax.numpy as jnp
import numpy as np

from .. import (
    controllers,
    disturbances,
    error_systems,
    learning,
    observers,
    plants,
    probing,
    references,
)
from .._closed_loop import ClosedLoop
from .._simulate import SolverSettings
from . import _schema as schema

# The named blocks of the learner's state X, per error system, for `learner.Q_on`.
STATE_BLOCKS = {
    "sliding_variable": {"e1": (0, 2), "s": (2, 4), "q_ref": (4, 6)},
    "kinematic": {"e_nu": (0, 3), "e_eta": (3, 6), "eta_d": (6, 9)},
}


def build_plant(config) -> plants.AbstractPlant:
    if isinstance(config, schema.TwoLinkArmConfig):
        return plants.TwoLinkArm(zeta=config.zeta, viscous_friction=config.viscous_friction)
    return plants.SurfaceVessel(inertia=config.inertia, damping=config.damping)


def build_reference(config) -> references.AbstractReference:
    return references.LinearExosystem(config.generator, config.offset, config.initial)


def build_disturbance(config, dim: int) -> disturbances.AbstractDisturbance:
    if isinstance(config, schema.SinusoidalDisturbanceConfig):
        return disturbances.SinusoidalDisturbance(config.amplitude, config.frequency, config.phase)
    if isinstance(config, schema.VesselDisturbanceConfig):
        return disturbances.VesselDisturbance(
            config.amplitude, config.frequency, config.phase, config.velocity_gain
        )
    return disturbances.ZeroDisturbance(dim)


def build_controller(config, dim: int) -> controllers.AbstractRobustController:
    if isinstance(config, schema.RISEConfig):
        return controllers.RISE(
            ks=config.ks,
            alpha=config.alpha,
            beta=jnp.broadcast_to(jnp.asarray(config.beta, float), (dim,)),
            subtract_initial=float(config.subtract_initial),
            sign_width=config.sign_width,
        )
    if isinstance(config, schema.TimeVaryingRISEConfig):
        return controllers.TimeVaryingRISE(
            ks0=config.ks0,
            gamma1=config.gamma1,
            delta1=config.delta1,
            alpha0=config.alpha0,
            gamma2=config.gamma2,
            delta2=config.delta2,
            beta=jnp.broadcast_to(jnp.asarray(config.beta, float), (dim,)),
            alpha_on_integral=1.0 if config.alpha_argument == "integral" else 0.0,
            subtract_initial=float(config.subtract_initial),
            sign_width=config.sign_width,
        )
    return controllers.NoRobustControl()


def state_weight(config: schema.ActorCriticConfig, blocks: dict, state_dim: int) -> np.ndarray:
    """`Q_T`: `Q` placed on the named blocks of `X`, zero elsewhere (3.15), (4.19)."""
    index = np.concatenate([np.arange(*blocks[name]) for name in config.Q_on])
    q_t = np.zeros((state_dim, state_dim))
    q_t[np.ix_(index, index)] = np.asarray(config.Q)
    return q_t


def build_learner(config, blocks: dict, state_dim: int) -> learning.AbstractLearner:
    if isinstance(config, schema.NoLearnerConfig):
        return learning.NoLearner()
    basis = learning.BASES[config.basis]()
    lam0 = np.asarray(config.covariance0, dtype=float)
    if lam0.ndim == 1:
        lam0 = np.diag(lam0)
    if config.covariance_policy == "reset":
        policy = learning.CovarianceReset(phi0=config.phi0, phi1=config.phi1)
    else:
        policy = learning.NoCovarianceReset()
    return learning.ActorCritic(
        basis=basis,
        state_weight=state_weight(config, blocks, state_dim),
        control_weight=config.R,
        kc=config.kc,
        normaliser=config.normaliser,
        ka1=config.ka1,
        ka2=config.ka2,
        actor_factor=config.actor_factor,
        cost_weight=config.cost_weight,
        critic_weights0=config.critic_weights0,
        actor_weights0=config.actor_weights0,
        covariance0=lam0,
        covariance_policy=policy,
    )


def build_probing(config, dim: int) -> probing.AbstractProbingSignal:
    if isinstance(config, schema.ThesisArmProbingConfig):
        return probing.ThesisArmProbing(config.amplitude, config.t_off)
    return probing.NoProbing(dim)


def build_settings(sim: schema.SimConfig) -> SolverSettings:
    return SolverSettings(
        solver=sim.solver,
        adaptive=sim.adaptive,
        rtol=sim.rtol,
        atol=sim.atol,
        dt=sim.dt,
        max_steps=sim.max_steps,
        max_events=sim.max_events,
    )


def build_error_system(config) -> error_systems.AbstractErrorSystem:
    if isinstance(config, schema.SlidingVariableConfig):
        return error_systems.SlidingVariableErrorSystem(config.a1)
    return error_systems.KinematicErrorSystem(config.b_eta)


def build_observer(config) -> observers.AbstractObserver:
    if isinstance(config, schema.NDOConfig):
        gain = observers.LinearObserverGain(scale=config.scale, matrix=config.L, start=0)
        return observers.NonlinearDisturbanceObserver(gain, config.initial_estimate)
    return observers.NoObserver()


def build_initial_state(config):
    if isinstance(config, schema.MechanicalInitialConfig):
        return plants.MechanicalState(
            q=jnp.asarray(config.q, float), dq=jnp.asarray(config.dq, float)
        )
    return plants.VesselState(eta=jnp.asarray(config.eta, float), nu=jnp.asarray(config.nu, float))


def build_loop(config: schema.StudyConfig) -> ClosedLoop:
    """The closed loop a study config describes."""
    plant = build_plant(config.plant)
    model = plant if config.model is None else build_plant(config.model)
    initial = build_initial_state(config.initial)
    dim = jnp.shape(jax.tree.leaves(initial)[0])[0]
    blocks = STATE_BLOCKS[config.error_system.kind]
    state_dim = max(stop for _, stop in blocks.values())
    return ClosedLoop(
        plant=plant,
        model=model,
        reference=build_reference(config.reference),
        disturbance=build_disturbance(config.disturbance, dim),
        error_system=build_error_system(config.error_system),
        controller=build_controller(config.controller, dim),
        learner=build_learner(config.learner, blocks, state_dim),
        observer=build_observer(config.observer),
        probing=build_probing(config.probing, dim),
        initial_plant_state=initial,
    )


def ideal_weights(config: schema.StudyConfig):
    learner = config.learner
    if isinstance(learner, schema.ActorCriticConfig) and learner.ideal_weights is not None:
        return np.asarray(learner.ideal_weights)
    return None
