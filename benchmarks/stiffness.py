"""How many steps the vessel with the observer needs at equal accuracy of the final weights,
with an explicit method (Tsit5) and with an L-stable implicit one (Kvaerno5), whose steps are
set by accuracy alone, not by the observer's poles.

    python benchmarks/stiffness.py [--quick] [--jsonl results.jsonl]

The thesis loop (`configs/vessel_ndo.toml`, one variant) over `t1` (5 s; 0.2 s with
`--quick`), each solver at several tolerances; the error is the relative max-norm error of
the final critic and actor weights against Dopri8 at 1e-12. Kvaerno5 stands in for any
stiff-aware step (implicit, IMEX or exponential in the observer): if it needs as many
accepted steps as Tsit5 at the accuracy a comparison demands, then the observer's poles are
not what sets the step count there. Step counts only: the implicit solver's Newton
iterations on the whole state make its wall time no guide to a stiff-aware explicit step's.
"""

import numpy as np
from _common import CONFIGS, Reporter, parser, setup_jax

jax = setup_jax()

from robust_adp.app._run import run_config  # noqa: E402
from robust_adp.app.config import load_config  # noqa: E402


def final_weights(t1: float, solver: str, tol: float):
    config = load_config(
        CONFIGS / "vessel_ndo.toml",
        [f"sim.t1={t1}", f"sim.solver='{solver}'", f"sim.rtol={tol}", f"sim.atol={tol}"],
    )
    run = run_config(config)
    learner = run.trajectory.final_state.learner
    weights = np.concatenate([np.ravel(learner.critic_weights), np.ravel(learner.actor_weights)])
    return weights, run


def main():
    args = parser(__doc__.splitlines()[0]).parse_args()
    report = Reporter("stiffness", args)
    t1 = 0.2 if args.quick else 5.0
    reference, _ = final_weights(t1, "dopri8", 1e-12)
    tolerances = [1e-8, 1e-6] if args.quick else [1e-8, 1e-7, 1e-6, 1e-5]
    for solver in ("tsit5", "kvaerno5"):
        for tol in tolerances:
            weights, run = final_weights(t1, solver, tol)
            trajectory = run.trajectory
            steps, rejected = int(trajectory.num_steps), int(trajectory.num_rejected_steps)
            error = np.max(np.abs(weights - reference)) / np.max(np.abs(reference))
            report.emit(
                {
                    "case": "vessel_ndo",
                    "t1": t1,
                    "solver": solver,
                    "tol": tol,
                    "weights_error": float(error),
                    "steps": steps,
                    "accepted": steps - rejected,
                    "rejected": rejected,
                }
            )
    report.table(
        ["solver", "tol", "weights_error", "steps", "accepted", "rejected"],
        f"The vessel with the observer, {t1} s: steps at each tolerance",
    )


if __name__ == "__main__":
    main()
