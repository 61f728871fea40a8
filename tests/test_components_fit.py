"""`ClosedLoop` refuses components that do not fit together, naming the pair, before anything
is traced; Modules refuse bad parameters with messages in API terms."""

# ruff: noqa: E501

import pytest

from robust_adp import (
    ClosedLoop,
    controllers,
    disturbances,
    error_systems,
    learning,
    observers,
    plants,
    probing,
    references,
)

ARM = plants.TwoLinkArm(zeta=[5.0, 1.0, 1.0, 1.2, 9.81])
VESSEL = plants.SurfaceVessel(
    inertia=[[20.0, 0.0, 0.0], [0.0, 19.0, 0.72], [0.0, 0.72, 2.7]],
    damping=[[0.72, 1.3, 5.8], [0.86, 36.0, 3.0], [-0.1, -2.0, 2.0], [-0.1, -5.0, 3.0], [6.0, 4.0, 4.0]],
)  # fmt: skip
CIRCLE2 = references.LinearExosystem([[0.0, 1.0], [-1.0, 0.0]], [0.0, 0.0], [0.0, 3.0])
ARM_START = plants.MechanicalState(q=[0.5, 0.0], dq=[0.9, 0.8])
SLIDING = error_systems.SlidingVariableErrorSystem([[15.6, 10.6], [10.6, 10.4]])
RISE2 = controllers.RISE(ks=[210.0, 210.0], alpha=[9.3, 149.0], beta=5.0)


def arm_loop(**changes):
    parts = dict(
        plant=ARM, reference=CIRCLE2, error_system=SLIDING, initial=ARM_START, controller=RISE2
    )
    return ClosedLoop(**(parts | changes))


def learner(size, basis=None, **changes):
    parts = dict(
        basis=basis or learning.ThesisArmBasis(),
        Q=[[1.0, 0.0], [0.0, 1.0]],
        Q_on=["s"],
        R=[[1.0, 0.0], [0.0, 1.0]],
        kc=1.0,
        normaliser=1.0,
        ka1=0.1,
        ka2=1.0,
        actor_factor=1.0,
        cost_weight=0.5,
        critic_weights0=[0.1] * size,
        actor_weights0=[0.1] * size,
        covariance0=[1.0] * size,
    )
    return learning.ActorCritic(**(parts | changes))


def test_a_fitting_arm_loop_builds():
    loop = arm_loop(learner=learner(8))
    assert loop.model is loop.plant
    assert isinstance(loop.observer, observers.NoObserver)


@pytest.mark.parametrize(
    "changes, pattern",
    [
        (
            {"error_system": error_systems.KinematicErrorSystem(0.5)},
            r"^error_system \(KinematicErrorSystem\) does not fit plant \(TwoLinkArm\)",
        ),
        (
            {"controller": controllers.RISE(ks=[1.0, 2.0, 3.0], alpha=[1.0] * 3, beta=1.0)},
            r"^controller\.alpha: has 3 entries, the feedback of SlidingVariableErrorSystem has 2",
        ),
        ({"model": VESSEL}, r"^model: a SurfaceVessel cannot be the nominal model of a TwoLinkArm"),
        (
            {"initial": plants.MechanicalState(q=[0.5, 0.0, 0.0], dq=[0.9, 0.8, 0.0])},
            r"^initial\.q: must have shape \(2,\)",
        ),
        (
            {"learner": learner(12, learning.ThesisVesselBasis())},
            r"^learner\.basis: ThesisVesselBasis needs X of size 9, got 6",
        ),
        ({"learner": learner(8, Q_on=["e_nu"])}, r"^learner\.Q_on: X has no block 'e_nu'"),
        (
            {"learner": learner(8, Q=[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])},
            r"^learner\.Q: must be 2x2 for Q_on = \['s'\]",
        ),
        (
            {
                "observer": observers.NonlinearDisturbanceObserver(
                    observers.LinearObserverGain(scale=1.0, matrix=[[1.0, 0.0, 0.0]] * 3),
                    [0.0, 0.0, 0.0],
                )
            },
            r"^observer \(NonlinearDisturbanceObserver\): estimates \(3,\) for 2 disturbance",
        ),
        (
            {"disturbance": disturbances.SinusoidalDisturbance([1.0] * 3, [1.0] * 3, [0.0] * 3)},
            r"^disturbance \(SinusoidalDisturbance\)",
        ),
        (
            {"probing": probing.SumOfSinusoidsProbing([[1.0]] * 3, [[2.0]] * 3, 5.0)},
            r"^probing \(SumOfSinusoidsProbing\)",
        ),
    ],
)
def test_components_that_do_not_fit_are_named(changes, pattern):
    with pytest.raises(ValueError, match=pattern):
        arm_loop(**changes)


@pytest.mark.parametrize(
    "build, pattern",
    [
        (lambda: controllers.RISE(ks=[-1.0, -1.0], alpha=[1.0, 1.0], beta=1.0),
         r"^ks: must be positive, got \[-1\., -1\.\]"),
        (lambda: controllers.RISE(ks=[1.0, 1.0], alpha=[1.0, 1.0], beta=1.0, subtract_initial=1.0),
         r"^subtract_initial: must be true or false"),
        (lambda: controllers.TimeVaryingRISE(ks0=[1.0], gamma1=1.0, delta1=1.0, alpha0=[1.0], gamma2=1.0, delta2=1.0, beta=1.0, alpha_argument="s"),
         r"^alpha_argument: must be one of \['integral', 'error'\]"),
        (lambda: learner(8, R=[[1.0, 2.0], [0.0, 1.0]]), r"^R: must be symmetric"),
        (lambda: learner(8, kc=float("nan")), r"^kc: must be finite"),
        (lambda: learner(7), r"^critic_weights0: must have shape \(8,\) \(the basis has 8 terms\)"),
        (lambda: learning.CovarianceReset(phi0=1.0, phi1=2.0), r"^phi1: must be smaller than phi0"),
        (lambda: plants.TwoLinkArm(zeta=[1.0, 1.0, 1.0, 1.2, 9.81]), r"^zeta: gives an inertia matrix"),
        (lambda: plants.SurfaceVessel(inertia=[[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]], damping=VESSEL.damping),
         r"^inertia: must be positive definite"),
        (lambda: references.LinearExosystem([[0.0]], [0.0, 0.0], [1.0, 2.0]),
         r"^generator: must have shape \(2, 2\) to match initial"),
        (lambda: error_systems.KinematicErrorSystem(0.0), r"^b_eta: must be positive"),
        (lambda: observers.LinearObserverGain(scale=-1.0, matrix=[[1.0]]), r"^scale: must be positive"),
        (lambda: probing.ThesisArmProbing(amplitude=-1.0), r"^amplitude: must be non-negative"),
    ],
)  # fmt: skip
def test_modules_refuse_bad_parameters(build, pattern):
    with pytest.raises(ValueError, match=pattern):
        build()
