"""Every argument of every public constructor and function, and every value of the options a
user picks by name, is pinned by a fast test in which a wrong use of it changes the asserted
value: `PINNED` names those tests, and the checks below fail when a registry entry, a public
callable, an argument or an option value is added without one (or a named test is gone, or is
marked `slow`).

A test is listed for an argument only where the value it uses is not a special case at which a
wrong use would go unseen (a gain of 1, `t0 = 0`, `G_d = G_u`, a symmetric or diagonal matrix,
the model equal to the plant). `tools/mutations.toml` holds the slips that check the claims.
"""

# ruff: noqa: E501

import ast
import inspect
import typing
from pathlib import Path

import pytest

import robust_adp as radp
from robust_adp.app.config import REGISTRIES
from robust_adp.app.tune._spec import ObjectiveSpec, TuneSpec

TESTS = Path(__file__).resolve().parent
NAMESPACES = ("plants", "references", "disturbances", "error_systems", "controllers",
              "learning", "observers", "probing", "metrics")  # fmt: skip

# Public names that are not built by a user to set behaviour: states and results the engines
# return, containers of signals, and output labels.
CONTAINERS = {
    "ClosedLoopState": "the loop's state, built by ClosedLoop.init",
    "Signals": "signals the loop returns",
    "Samples": "metric samples the loop returns",
    "Trajectory": "what simulate returns",
    "TuneResult": "what tune returns",
    "SweepResults": "what sweep returns",
    "plants.MechanicalState": "a plant state",
    "plants.VesselState": "a plant state",
    "references.ReferenceSignals": "signals a reference returns",
    "error_systems.ErrorSignals": "signals an error system returns",
    "controllers.ControllerInputs": "what the loop hands a controller",
    "controllers.PIDState": "a controller state",
    "controllers.RISEState": "a controller state",
    "controllers.TimeVaryingRISEState": "a controller state",
    "learning.ActorCriticState": "a learner state",
    "learning.LearnerOutput": "what a learner returns",
    "observers.NDOState": "an observer state",
}

_PLANTS = "tests/test_plants.py::"
_USER_PLANTS = "tests/test_user_plants.py::"
_VESSEL = "tests/test_vessel.py::"
_CLOSED = "tests/test_closed_loop.py::"
_CONTROLLERS = "tests/test_controllers.py::"
_BASELINES = "tests/test_baselines.py::"
_LEARNING = "tests/test_learning.py::"
_USER = "tests/test_user_components.py::"
_PROBING = "tests/test_probing.py::"
_OBSERVERS = "tests/test_observers.py::"
_DISTURBANCES = "tests/test_disturbances.py::"
_METRICS = "tests/test_metrics.py::"
_AXES = "tests/test_axes.py::"
_TUNE = "tests/test_tune.py::"
_TARGETS = "tests/test_tune_targets.py::"
_OPTIONS = "tests/test_metric_options.py::"
_INTEGRATE = "tests/test_integrate.py::"
_SWEEP = "tests/test_sweep.py::"
_SIMULATE = "tests/test_simulate.py::"

ARM_MATRICES = _PLANTS + "test_matrices_match_independent_implementation"
OWN_CGF = _USER_PLANTS + "test_a_users_own_c_g_and_f_are_called_with_the_right_arguments"
OWN_C = _USER_PLANTS + "test_a_users_own_c_replaces_the_christoffel_one"
ARM_FIELD = _CLOSED + "test_arm_vector_field_matches_the_reference_at_random_states"
RISE_LAW = _CONTROLLERS + "test_rise_estimate_and_rho_rate_away_from_the_initial_error"
TV_LAW = _CONTROLLERS + "test_time_varying_rise_estimate_away_from_the_initial_error"
SMOOTH_SIGN = _CONTROLLERS + "test_a_smooth_sign_of_the_given_width_replaces_sgn_in_the_rho_rate"
PID_LAWS = _BASELINES + "test_pd_and_pid_laws_are_their_formulas"
DENSE_LQR = _BASELINES + "test_lqr_with_dense_weights_is_scipys_gain_about_its_equilibrium"
GAINS = _LEARNING + "test_the_actor_critic_laws_at_every_gain_away_from_its_special_value"
INITIAL = _LEARNING + "test_the_initial_state_is_the_initial_weights_and_covariance"
SINUSOIDS = _PROBING + "test_sinusoid_products_with_phases_and_powers_are_their_closed_form"
G_D_RATE = _OBSERVERS + "test_the_internal_rate_uses_g_u_for_the_control_and_g_d_for_the_estimate"
G_D_LOOP = (
    _CLOSED + "test_an_observer_with_g_d_unlike_g_u_estimates_the_disturbance_at_its_gain_rate"
)
MISMATCH = _CLOSED + "test_the_learner_and_error_system_see_the_model_and_the_plant_moves_as_itself"
EULER = _SIMULATE + "test_a_fixed_step_euler_run_from_t0_is_the_euler_recursion"
DRAWS = _AXES + "test_monte_carlo_draws_follow_their_distribution"
AXIS_NAMES = _AXES + "test_the_names_of_axes_and_draws_name_the_dimensions_and_coordinates"
SEEDED = _AXES + "test_the_draws_of_one_monte_carlo_axis_are_independent_and_seeded"
WORST_CASE = _TUNE + "test_a_worst_case_normalised_tuning_starts_at_one_and_follows_the_closed_form"
TUNED_LOOP = _TUNE + "test_the_tuned_loop_holds_the_best_values"
HANDED = _TUNE + "test_tune_hands_the_optimiser_settings_to_minimise"
SETTLE = _SWEEP + "test_the_observer_convergence_time_of_a_sweep_uses_its_settle_fraction"
FAILING_BATCH = (
    _SWEEP + "test_a_lockstep_batch_with_a_failing_variant_is_rerun_on_independent_steps"
)
ONE_BLOCK = _SWEEP + "test_one_block_of_a_chunked_sweep_keeps_its_variants_states"
PYTHON_SWEEP = _SWEEP + "test_python_sweep_equals_single_runs_within_the_solver_error"
SIM_OPTIONS = "tests/test_config.py::test_simulation_settings_become_simulates_options"
TERMS = _TUNE + "test_objective_terms_are_the_metrics_of_the_trajectory"

# (public name, argument) -> the fast tests in which a wrong use of it changes what they assert.
PINNED: dict[tuple[str, str], tuple[str, ...]] = {
    # plants
    ("plants.TwoLinkArm", "zeta"): (ARM_MATRICES,),
    ("plants.TwoLinkArm", "viscous_friction"): (_PLANTS + "test_viscous_friction_opposes_the_motion",),
    ("plants.SurfaceVessel", "inertia"): (_VESSEL + "test_vessel_matrices_match_independent_implementation", _VESSEL + "test_plant_vector_field_is_the_equation_of_motion"),
    ("plants.SurfaceVessel", "damping"): (_VESSEL + "test_vessel_matrices_match_independent_implementation",),
    ("plants.EulerLagrangeSystem", "dimension"): (_USER_PLANTS + "test_bad_user_plants_are_refused", _USER_PLANTS + "test_the_arm_written_as_a_user_plant_runs_the_thesis_loop_identically"),
    ("plants.EulerLagrangeSystem", "M"): (OWN_CGF, _USER_PLANTS + "test_a_users_own_c_drives_the_vector_field"),
    ("plants.EulerLagrangeSystem", "parameters"): (_USER_PLANTS + "test_parameters_are_leaves_a_sweep_and_a_gradient_see",),
    ("plants.EulerLagrangeSystem", "C"): (OWN_CGF, OWN_C),
    ("plants.EulerLagrangeSystem", "G"): (OWN_CGF,),
    ("plants.EulerLagrangeSystem", "F"): (OWN_CGF, _USER_PLANTS + "test_a_users_own_c_drives_the_vector_field"),
    ("plants.EulerLagrangeSystem", "labels"): (_USER_PLANTS + "test_labels_and_units_name_the_coordinates_and_their_forces",),
    ("plants.EulerLagrangeSystem", "units"): (_USER_PLANTS + "test_labels_and_units_name_the_coordinates_and_their_forces",),
    ("plants.ControlAffineSystem", "drift"): (_PLANTS + "test_a_control_affine_disturbance_enters_through_the_input_matrix",),
    ("plants.ControlAffineSystem", "input_matrix"): (_PLANTS + "test_a_control_affine_disturbance_enters_through_the_input_matrix", DENSE_LQR),
    ("plants.ControlAffineSystem", "state_dim"): (_PLANTS + "test_a_control_affine_plant_checks_its_state_dimension",),
    ("plants.rotation", "psi"): (_VESSEL + "test_rotation_is_a_rotation",),
    # references
    ("references.LinearExosystem", "generator"): ("tests/test_references.py::test_a_linear_exosystem_with_a_dense_generator_and_an_offset", ARM_FIELD),
    ("references.LinearExosystem", "offset"): ("tests/test_references.py::test_a_linear_exosystem_with_a_dense_generator_and_an_offset",),
    ("references.LinearExosystem", "initial"): ("tests/test_references.py::test_a_linear_exosystem_with_a_dense_generator_and_an_offset",),
    ("references.FunctionReference", "function"): (_USER + "test_function_reference_derivatives_are_the_closed_forms",),
    ("references.FunctionReference", "parameters"): (_USER + "test_function_reference_derivatives_are_the_closed_forms",),
    ("references.FunctionReference", "t0"): (_USER + "test_a_function_reference_starts_its_clock_at_its_t0",),
    # disturbances
    ("disturbances.SinusoidalDisturbance", "amplitude"): (_DISTURBANCES + "test_sinusoidal_disturbance_is_amplitude_sin_frequency_t_plus_phase", G_D_LOOP),
    ("disturbances.SinusoidalDisturbance", "frequency"): (_DISTURBANCES + "test_sinusoidal_disturbance_is_amplitude_sin_frequency_t_plus_phase", G_D_LOOP),
    ("disturbances.SinusoidalDisturbance", "phase"): (_DISTURBANCES + "test_sinusoidal_disturbance_is_amplitude_sin_frequency_t_plus_phase", G_D_LOOP),
    ("disturbances.VesselDisturbance", "amplitude"): (_DISTURBANCES + "test_vessel_disturbance_adds_the_earth_frame_velocity_times_its_gain",),
    ("disturbances.VesselDisturbance", "frequency"): (_DISTURBANCES + "test_vessel_disturbance_adds_the_earth_frame_velocity_times_its_gain",),
    ("disturbances.VesselDisturbance", "phase"): (_DISTURBANCES + "test_vessel_disturbance_adds_the_earth_frame_velocity_times_its_gain",),
    ("disturbances.VesselDisturbance", "velocity_gain"): (_DISTURBANCES + "test_vessel_disturbance_adds_the_earth_frame_velocity_times_its_gain",),
    ("disturbances.ZeroDisturbance", "dim"): (_DISTURBANCES + "test_zero_disturbance_has_its_dimension",),
    # error systems
    ("error_systems.SlidingVariableErrorSystem", "a1"): (ARM_FIELD, _LEARNING + "test_learning_laws_match_the_independent_implementation"),
    ("error_systems.KinematicErrorSystem", "b_eta"): (_VESSEL + "test_error_system_reproduces_the_plant_exactly_at_random_states",),
    # controllers
    ("controllers.RISE", "ks"): (RISE_LAW,),
    ("controllers.RISE", "alpha"): (RISE_LAW,),
    ("controllers.RISE", "beta"): (RISE_LAW, SMOOTH_SIGN),
    ("controllers.RISE", "subtract_initial"): (RISE_LAW,),
    ("controllers.RISE", "sign_width"): (SMOOTH_SIGN,),
    ("controllers.TimeVaryingRISE", "ks0"): (TV_LAW,),
    ("controllers.TimeVaryingRISE", "gamma1"): (TV_LAW,),
    ("controllers.TimeVaryingRISE", "delta1"): (TV_LAW,),
    ("controllers.TimeVaryingRISE", "alpha0"): (TV_LAW,),
    ("controllers.TimeVaryingRISE", "gamma2"): (TV_LAW,),
    ("controllers.TimeVaryingRISE", "delta2"): (TV_LAW,),
    ("controllers.TimeVaryingRISE", "beta"): (TV_LAW, SMOOTH_SIGN),
    ("controllers.TimeVaryingRISE", "alpha_argument"): (TV_LAW,),
    ("controllers.TimeVaryingRISE", "subtract_initial"): (TV_LAW,),
    ("controllers.TimeVaryingRISE", "sign_width"): (SMOOTH_SIGN,),
    ("controllers.PD", "kp"): (PID_LAWS,),
    ("controllers.PD", "kd"): (PID_LAWS,),
    ("controllers.PID", "kp"): (PID_LAWS,),
    ("controllers.PID", "ki"): (PID_LAWS,),
    ("controllers.PID", "kd"): (PID_LAWS,),
    ("controllers.ComputedTorque", "kp"): (_BASELINES + "test_computed_torque_is_its_formula_with_the_loops_model", _CLOSED + "test_a_model_based_controller_is_handed_the_model"),
    ("controllers.ComputedTorque", "kd"): (_BASELINES + "test_computed_torque_is_its_formula_with_the_loops_model", _CLOSED + "test_a_model_based_controller_is_handed_the_model"),
    ("controllers.LQR", "Q"): (DENSE_LQR,),
    ("controllers.LQR", "R"): (DENSE_LQR,),
    ("controllers.LQR", "x_eq"): (DENSE_LQR,),
    ("controllers.LQR", "u_eq"): (DENSE_LQR,),
    ("controllers.saturated_power_gain", "x"): (_CONTROLLERS + "test_proportional_gain_matches_2_30_on_both_sides_of_delta1",),
    ("controllers.saturated_power_gain", "k0"): (_CONTROLLERS + "test_proportional_gain_matches_2_30_on_both_sides_of_delta1",),
    ("controllers.saturated_power_gain", "gamma"): (_CONTROLLERS + "test_proportional_gain_matches_2_30_on_both_sides_of_delta1",),
    ("controllers.saturated_power_gain", "delta"): (_CONTROLLERS + "test_proportional_gain_matches_2_30_on_both_sides_of_delta1",),
    ("controllers.sign", "x"): (_CONTROLLERS + "test_smoothed_sign_has_gradient_and_exact_sign_does_not",),
    ("controllers.sign", "width"): (_CONTROLLERS + "test_smoothed_sign_has_gradient_and_exact_sign_does_not", SMOOTH_SIGN),
    ("controllers.solve_continuous_are", "a"): (_BASELINES + "test_riccati_solution_and_gain_equal_scipys",),
    ("controllers.solve_continuous_are", "b"): (_BASELINES + "test_riccati_solution_and_gain_equal_scipys",),
    ("controllers.solve_continuous_are", "q"): (_BASELINES + "test_riccati_solution_and_gain_equal_scipys",),
    ("controllers.solve_continuous_are", "r"): (_BASELINES + "test_riccati_solution_and_gain_equal_scipys",),
    ("controllers.solve_lyapunov", "a"): (_BASELINES + "test_lyapunov_solve_and_bass_gain",),
    ("controllers.solve_lyapunov", "w"): (_BASELINES + "test_lyapunov_solve_and_bass_gain",),
    ("controllers.stabilising_gain", "a"): (_BASELINES + "test_lyapunov_solve_and_bass_gain",),
    ("controllers.stabilising_gain", "b"): (_BASELINES + "test_lyapunov_solve_and_bass_gain",),
    # learning
    ("learning.ActorCritic", "basis"): (_LEARNING + "test_learning_laws_match_the_independent_implementation", GAINS),
    **{("learning.ActorCritic", name): (GAINS,) for name in ("Q", "R", "kc", "normaliser", "ka1", "ka2", "actor_factor", "cost_weight", "Q_on")},
    **{("learning.ActorCritic", name): (INITIAL,) for name in ("critic_weights0", "actor_weights0", "covariance0")},
    ("learning.ActorCritic", "covariance_policy"): (_SIMULATE + "test_covariance_reset_fires_where_the_smallest_eigenvalue_crosses_phi1",),
    ("learning.QuadraticBasis", "dim"): (_LEARNING + "test_quadratic_basis_lists_the_monomials_row_by_row", _USER + "test_a_basis_refuses_a_state_one_entry_too_short"),
    ("learning.PolynomialBasis", "variables"): (_USER + "test_polynomial_basis_gathers_its_variables_in_the_order_given", _USER + "test_a_basis_refuses_a_state_one_entry_too_short"),
    ("learning.PolynomialBasis", "degree"): (_USER + "test_polynomial_basis_lists_every_monomial_once_in_order",),
    ("learning.PolynomialBasis", "min_degree"): (_USER + "test_polynomial_basis_size_and_jacobian_at_the_origin",),
    ("learning.FunctionBasis", "function"): (_USER + "test_a_user_basis_from_a_config",),
    ("learning.FunctionBasis", "num_terms"): (_USER + "test_a_user_basis_from_a_config",),
    ("learning.FunctionBasis", "names"): (_USER + "test_a_function_basis_takes_names_for_its_terms",),
    ("learning.CovarianceReset", "phi0"): (_LEARNING + "test_covariance_reset_policy",),
    ("learning.CovarianceReset", "phi1"): (_LEARNING + "test_covariance_reset_policy",),
    # observers
    ("observers.NonlinearDisturbanceObserver", "gain"): (G_D_RATE, _OBSERVERS + "test_the_gain_matrix_is_dp_dx_times_g_d"),
    ("observers.NonlinearDisturbanceObserver", "initial_estimate"): (_OBSERVERS + "test_the_initial_estimate_is_read_at_the_initial_state",),
    ("observers.LinearObserverGain", "scale"): (_OBSERVERS + "test_linear_gain_reads_its_block_of_the_state", G_D_RATE),
    ("observers.LinearObserverGain", "matrix"): (_OBSERVERS + "test_linear_gain_reads_its_block_of_the_state", G_D_RATE),
    ("observers.LinearObserverGain", "start"): (_OBSERVERS + "test_linear_gain_reads_its_block_of_the_state", G_D_RATE),
    # probing
    ("probing.NoProbing", "dim"): (_PROBING + "test_no_probing_is_zero_of_its_dimension_and_has_no_jumps",),
    ("probing.ThesisArmProbing", "amplitude"): (_PROBING + "test_thesis_arm_probing_is_3_43_before_the_switch_off_and_zero_from_it",),
    ("probing.ThesisArmProbing", "t_off"): (_PROBING + "test_thesis_arm_probing_is_3_43_before_the_switch_off_and_zero_from_it",),
    **{("probing.SumOfSinusoidsProbing", name): (SINUSOIDS,) for name in ("amplitude", "frequency", "phase", "power")},
    ("probing.SumOfSinusoidsProbing", "t_off"): (_PROBING + "test_sinusoid_products_switch_off_exactly_at_t_off_a_declared_jump_of_the_loop",),
    ("probing.FunctionProbing", "function"): (_USER + "test_function_probing_is_its_function_until_the_switch_off",),
    ("probing.FunctionProbing", "t_off"): (_USER + "test_function_probing_is_its_function_until_the_switch_off",),
    ("probing.FunctionProbing", "parameters"): (_USER + "test_function_probing_is_its_function_until_the_switch_off",),
    # the closed loop and the engines
    ("ClosedLoop", "plant"): (MISMATCH,),
    ("ClosedLoop", "model"): (MISMATCH, _CLOSED + "test_a_model_based_controller_is_handed_the_model"),
    ("ClosedLoop", "reference"): (ARM_FIELD, _USER + "test_the_arm_tracks_a_function_reference_as_it_tracks_the_exosystem"),
    ("ClosedLoop", "error_system"): (G_D_LOOP, ARM_FIELD),
    ("ClosedLoop", "initial"): (EULER,),
    ("ClosedLoop", "disturbance"): (G_D_LOOP, MISMATCH),
    ("ClosedLoop", "controller"): (ARM_FIELD, _CLOSED + "test_a_model_based_controller_is_handed_the_model"),
    ("ClosedLoop", "learner"): (ARM_FIELD,),
    ("ClosedLoop", "observer"): (G_D_LOOP,),
    ("ClosedLoop", "probing"): (G_D_LOOP, ARM_FIELD),
    ("regulator", "drift"): (EULER, "tests/test_regulator.py::test_closed_form_value_solves_the_hjb"),
    ("regulator", "input_matrix"): (EULER, "tests/test_regulator.py::test_closed_form_value_solves_the_hjb"),
    ("regulator", "learner"): ("tests/test_regulator.py::test_closed_form_value_solves_the_hjb",),
    ("regulator", "x0"): (EULER,),
    ("regulator", "probing"): ("tests/test_regulator.py::test_critic_and_actor_converge_to_the_optimal_weights",),
    ("regulator", "controller"): ("tests/test_examples.py::test_regulator_with_a_controller_is_the_config_loop",),
    **{("simulate", name): (EULER,) for name in ("loop", "t1", "t0", "solver", "stepsize_controller", "dt0", "max_steps", "sample_dt", "output_dt")},
    ("simulate", "max_events"): (_SIMULATE + "test_running_out_of_events_before_t1_is_reported",),
    ("simulate", "adjoint"): (WORST_CASE, _SIMULATE + "test_implicit_solver_solves_the_loop"),
    **{("sweep", name): (PYTHON_SWEEP,) for name in ("loop", "axes", "sim")},
    ("sweep", "metrics"): (SETTLE,),
    **{("sweep", name): (ONE_BLOCK,) for name in ("chunk_size", "block", "trajectories", "decimate")},
    ("sweep", "stepping"): (FAILING_BATCH,),
    ("sweep", "devices"): (FAILING_BATCH,),
    ("sweep", "sensitivities"): (_SWEEP + "test_sensitivities_of_nonlinear_leaves_agree_with_central_differences",),
    **{("tune", name): (WORST_CASE, TUNED_LOOP) for name in ("loop", "params", "objective", "optimizer", "sim", "scenarios", "aggregate", "iterations")},
    **{("tune", name): (HANDED,) for name in ("metrics", "checkpoints", "rtol", "gtol", "patience", "max_halvings", "callback", "check_tolerance")},
    ("tune", "gradient"): (WORST_CASE, HANDED),
    # axes, tuning parameters and objectives
    ("Grid", "path"): (PYTHON_SWEEP,),
    ("Grid", "values"): (PYTHON_SWEEP, AXIS_NAMES),
    ("Grid", "name"): (AXIS_NAMES, ONE_BLOCK),
    ("Zip", "axes"): (AXIS_NAMES,),
    ("Zip", "name"): (AXIS_NAMES,),
    ("Uniform", "path"): (DRAWS, PYTHON_SWEEP),
    ("Uniform", "low"): (DRAWS,),
    ("Uniform", "high"): (DRAWS,),
    ("Uniform", "name"): (AXIS_NAMES,),
    ("LogUniform", "path"): (DRAWS,),
    ("LogUniform", "low"): (DRAWS,),
    ("LogUniform", "high"): (DRAWS,),
    ("LogUniform", "name"): (AXIS_NAMES,),
    ("MetricObjective", "targets"): (_TARGETS + "test_the_objective_is_the_weighted_squared_relative_distance",),
    ("MetricSettings", "rmse_reduction"): (_TARGETS + "test_the_rmse_term_follows_the_metric_settings", _OPTIONS + "test_a_run_reports_its_rmse_definition_over_its_saved_samples"),
    ("MetricSettings", "rmse_window"): (_TARGETS + "test_the_rmse_term_follows_the_metric_settings", _OPTIONS + "test_a_run_reports_its_rmse_definition_over_its_saved_samples"),
    ("metrics.rmse", "reduction"): (_OPTIONS + "test_each_reduction_against_numpy", _OPTIONS + "test_the_window_keeps_the_samples_inside_it_ends_included"),
    ("metrics.rmse", "mask"): (_OPTIONS + "test_the_window_keeps_the_samples_inside_it_ends_included",),
    ("metrics.window_mask", "sample_ts"): (_OPTIONS + "test_the_window_keeps_the_samples_inside_it_ends_included",),
    ("metrics.window_mask", "window"): (_OPTIONS + "test_the_window_keeps_the_samples_inside_it_ends_included",),
    ("metrics.trajectory_metrics", "sample_dt"): (_OPTIONS + "test_the_integral_forms_take_the_reduction",),
    ("metrics.rmse_of_integral", "squared_error_integral"): (_INTEGRATE + "test_integrals_of_a_closed_form_loop_are_exact", _OPTIONS + "test_the_integral_forms_take_the_reduction"),
    ("metrics.rmse_of_integral", "duration"): (_INTEGRATE + "test_integrals_of_a_closed_form_loop_are_exact", _OPTIONS + "test_the_integral_forms_take_the_reduction"),
    ("metrics.rmse_of_integral", "reduction"): (_OPTIONS + "test_the_integral_forms_take_the_reduction",),
    ("metrics.energy_of_integral", "absolute_input_integral"): (_INTEGRATE + "test_integrals_of_a_closed_form_loop_are_exact", _OPTIONS + "test_the_integral_forms_take_the_reduction"),
    ("metrics.energy_of_integral", "sample_dt"): (_INTEGRATE + "test_integrals_of_a_closed_form_loop_are_exact",),
    ("MetricSettings", "integrals"): (_OPTIONS + "test_a_sweep_with_integrals_asks_for_them_and_samples_only_the_observer",),
    ("simulate", "integrals"): (_INTEGRATE + "test_integrals_of_a_closed_form_loop_are_exact",),
    ("simulate", "sampled"): (_INTEGRATE + "test_the_grid_keeps_only_the_sampled_fields",),
    ("metrics.trajectory_metrics", "rmse_reduction"): (_OPTIONS + "test_trajectory_metrics_take_the_definition",),
    ("metrics.trajectory_metrics", "rmse_window"): (_OPTIONS + "test_trajectory_metrics_take_the_definition",),
    ("Normal", "path"): (DRAWS,),
    ("Normal", "mean"): (DRAWS,),
    ("Normal", "std"): (DRAWS,),
    ("Normal", "name"): (AXIS_NAMES,),
    ("Percent", "path"): (DRAWS,),
    ("Percent", "percent"): (DRAWS, SEEDED),
    ("Percent", "name"): (AXIS_NAMES,),
    ("MonteCarlo", "samples"): (DRAWS, AXIS_NAMES),
    ("MonteCarlo", "params"): (SEEDED,),
    ("MonteCarlo", "seed"): (SEEDED,),
    ("TuneParameter", "path"): (TUNED_LOOP,),
    ("TuneParameter", "initial"): (_TUNE + "test_a_log_parameter_takes_relative_steps",),
    ("TuneParameter", "lower"): (_TUNE + "test_bounds_hold_at_every_iteration", HANDED),
    ("TuneParameter", "upper"): (_TUNE + "test_bounds_hold_at_every_iteration",),
    ("TuneParameter", "log"): (_TUNE + "test_a_log_parameter_takes_relative_steps",),
    ("TuneParameter", "name"): (WORST_CASE,),
    ("MetricObjective", "weights"): (TERMS,),
    ("MetricObjective", "normalise"): (WORST_CASE, _TUNE + "test_a_normalised_objective_is_scaled_by_the_aggregate_of_the_scenarios"),
    ("MetricObjective", "scale"): (TERMS,),
    # metrics
    ("metrics.rmse", "tracking_error"): (_METRICS + "test_rmse_is_the_root_mean_over_samples_of_the_summed_squared_components",),
    ("metrics.energy", "plant_input"): (_METRICS + "test_energy_is_the_sum_of_absolute_inputs_over_samples_and_channels",),
    ("metrics.weight_error", "weights"): (_METRICS + "test_weight_error_is_the_euclidean_norm",),
    ("metrics.weight_error", "ideal"): (_METRICS + "test_weight_error_is_the_euclidean_norm",),
    ("metrics.rmse_against_length", "tracking_error"): (_METRICS + "test_rmse_against_length_is_the_rmse_of_every_prefix",),
    **{("metrics.settling_time", name): (_METRICS + "test_an_error_exactly_at_the_threshold_has_settled", _METRICS + "test_settling_time_is_the_first_sample_after_the_last_excursion") for name in ("ts", "error", "fraction")},
    ("metrics.trajectory_metrics", "trajectory"): (_METRICS + "test_trajectory_metrics_select_the_error_components",),
    ("metrics.trajectory_metrics", "components"): (_METRICS + "test_trajectory_metrics_select_the_error_components",),
    ("metrics.trajectory_metrics", "ideal"): (_METRICS + "test_trajectory_metrics_select_the_error_components",),
    ("metrics.trajectory_metrics", "settle_fraction"): (_METRICS + "test_the_observer_convergence_time_uses_the_fraction_it_is_given",),
    **{("leaf_path", name): ("tests/test_leaf_path.py::test_resolve_fields", "tests/test_leaf_path.py::test_get") for name in ("tree", "path")},
    **{("LeafPath", name): ("tests/test_leaf_path.py::test_resolve_fields",) for name in ("path", "attributes", "index")},
    # the settings a config's [sim] and [metrics] tables give
    **{("SimulationSettings", name): (SIM_OPTIONS,) for name in ("t1", "t0", "solver", "adaptive", "rtol", "atol", "dt", "max_steps", "max_events", "sample_dt", "output_dt")},
    ("MetricSettings", "error_components"): (TERMS,),
    ("MetricSettings", "settle_fraction"): (SETTLE,),
    ("MetricSettings", "ideal_weights"): (TERMS,),
}  # fmt: skip

# Arguments no fast test can pin, and why.
EXEMPT = {
    ("simulate", "progress"): "a progress bar on the terminal: nothing in the result depends on it",
}

# The values of the options a user picks by name -> the fast tests that pin each value.
OPTIONS: dict[tuple[str, str, object], tuple[str, ...]] = {
    ("sweep", "stepping", "lockstep"): (FAILING_BATCH,),
    ("sweep", "stepping", "independent"): (FAILING_BATCH, ONE_BLOCK),
    ("tune", "aggregate", "max"): (WORST_CASE, _TUNE + "test_a_normalised_objective_is_scaled_by_the_aggregate_of_the_scenarios"),
    ("tune", "aggregate", "mean"): (_TUNE + "test_a_tuning_run_measures_its_gradient_against_a_forward_rollout", _TUNE + "test_a_normalised_objective_is_scaled_by_the_aggregate_of_the_scenarios"),
    ("tune", "gradient", "forward"): (WORST_CASE,),
    ("MetricObjective", "normalise", True): (WORST_CASE, _TUNE + "test_a_tuning_run_measures_its_gradient_against_a_forward_rollout"),
    ("MetricObjective", "normalise", False): (TERMS, HANDED),
    ("MonteCarlo", "params", "Uniform"): (DRAWS,),
    ("MonteCarlo", "params", "Normal"): (DRAWS, WORST_CASE),
    ("MonteCarlo", "params", "Percent"): (DRAWS,),
    ("MonteCarlo", "params", "LogUniform"): (DRAWS, _AXES + "test_a_loguniform_draw_is_uniform_in_the_logarithm"),
    ("SimulationSettings", "adaptive", True): (SIM_OPTIONS,),
    ("SimulationSettings", "adaptive", False): (SIM_OPTIONS, EULER),
}  # fmt: skip

# Option values whose only tests are slow (over 20 s each), and those tests.
SLOW_ONLY = {
    ("tune", "gradient", "reverse"): (
        _TUNE + "test_tune_recovers_the_lqr_gain_through_an_inverted_matrix_gain",
        _TUNE + "test_arm_gradients_agree_with_central_finite_differences",
    ),
}


def _public_callables() -> dict[str, object]:
    """Every public non-abstract class and function of `robust_adp` and its namespaces, by
    the name it is reached under (`"ClosedLoop"`, `"plants.TwoLinkArm"`)."""
    found = {}
    for prefix, module in [("", radp)] + [(f"{n}.", getattr(radp, n)) for n in NAMESPACES]:
        # A namespace lists its names in `__all__`, or re-exports them `X as X` (the top level).
        names = getattr(module, "__all__", [n for n in vars(module) if not n.startswith("_")])
        for name in names:
            obj = getattr(module, name)
            if inspect.ismodule(obj) or not callable(obj) or isinstance(obj, dict):
                continue
            if inspect.isclass(obj) and inspect.isabstract(obj):
                continue
            found.setdefault(prefix + name, obj)
    return found


def _arguments(obj) -> list[str]:
    return [
        p.name
        for p in inspect.signature(obj).parameters.values()
        if p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)
    ]


def test_every_registry_entry_is_a_public_name():
    public = set(_public_callables().values())
    missing = [
        f"{base.__name__}:{kind}"
        for base, registry in REGISTRIES.items()
        for kind, cls in registry.items()
        if cls not in public
    ]
    assert not missing, missing


def test_every_argument_of_every_public_callable_is_pinned_by_a_test():
    wanted = {
        (name, argument)
        for name, obj in _public_callables().items()
        if name not in CONTAINERS
        for argument in _arguments(obj)
    }
    listed = set(PINNED) | set(EXEMPT)
    assert not sorted(wanted - listed), f"arguments without a test: {sorted(wanted - listed)}"
    assert not sorted(listed - wanted), f"no such argument: {sorted(listed - wanted)}"
    assert all(PINNED.values()) and all(EXEMPT.values())
    unknown = set(CONTAINERS) - set(_public_callables())
    assert not unknown, f"not public: {sorted(unknown)}"


def _literal(annotation) -> set:
    (values,) = [typing.get_args(a) for a in [annotation] if typing.get_origin(a) is typing.Literal]
    return set(values)


def _option_values() -> set[tuple[str, str, object]]:
    """The values of every option chosen by name: from the `Literal` annotations of `sweep`
    and of the tuning spec, the distributions a `MonteCarlo` takes, and the booleans."""
    stepping = _literal(inspect.signature(radp.sweep).parameters["stepping"].annotation)
    aggregate = _literal(ObjectiveSpec.model_fields["aggregate"].annotation)
    gradient = _literal(TuneSpec.model_fields["gradient"].annotation)
    union, _ = typing.get_args(typing.get_type_hints(radp.MonteCarlo)["params"])  # tuple[U, ...]
    distributions = {cls.__name__ for cls in typing.get_args(union)}
    return (
        {("sweep", "stepping", v) for v in stepping}
        | {("tune", "aggregate", v) for v in aggregate}
        | {("tune", "gradient", v) for v in gradient}
        | {("MetricObjective", "normalise", v) for v in (True, False)}
        | {("MonteCarlo", "params", v) for v in distributions}
        | {("SimulationSettings", "adaptive", v) for v in (True, False)}
    )


def test_every_value_of_every_named_option_is_pinned_by_a_test():
    values = _option_values()
    listed = set(OPTIONS) | set(SLOW_ONLY)
    assert not sorted(values - listed, key=str), (
        f"without a test: {sorted(values - listed, key=str)}"
    )
    assert not sorted(listed - values, key=str), (
        f"no such option: {sorted(listed - values, key=str)}"
    )
    assert all(OPTIONS.values()) and all(SLOW_ONLY.values())


def _tests_of(path: Path) -> dict[str, bool]:
    """The module-level test functions of a file and whether each is marked slow (a
    parametrized test with some slow cases has fast ones)."""
    tree = ast.parse(path.read_text())
    module_slow = any(
        isinstance(node, ast.Assign)
        and any(getattr(t, "id", None) == "pytestmark" for t in node.targets)
        and "slow" in ast.unparse(node.value)
        for node in tree.body
    )
    return {
        node.name: module_slow
        or any(ast.unparse(d) == "pytest.mark.slow" for d in node.decorator_list)
        for node in tree.body
        if isinstance(node, ast.FunctionDef) and node.name.startswith("test_")
    }


@pytest.mark.parametrize("table", ["PINNED", "OPTIONS", "SLOW_ONLY"])
def test_the_named_tests_exist_and_the_pinning_ones_are_fast(table):
    entries = globals()[table]
    files: dict[str, dict[str, bool]] = {}
    problems = []
    for key, nodes in entries.items():
        for node in nodes:
            file, _, name = node.partition("::")
            if file not in files:
                path = TESTS.parent / file
                files[file] = _tests_of(path) if path.is_file() else {}
            if name not in files[file]:
                problems.append(f"{key}: {node} does not exist")
            elif files[file][name] != (table == "SLOW_ONLY"):
                problems.append(f"{key}: {node} is {'' if files[file][name] else 'not '}slow")
    assert not problems, "\n".join(problems)
