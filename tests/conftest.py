"""Fixtures shared by the test modules: the default scene and its simulator, built once.

Issue 27's planted faults, each planted once in a copy of the package and seen failing:

=========================================================  =================================================
fault                                                      failing test
=========================================================  =================================================
estimate x 1.04 (probability.success_probability_linear)   test_probability.py: 27 tests, e.g.
                                                           test_one_half_plane_update_matches_rejection_...
                                                           and test_experiments.py::test_the_accuracy_
                                                           table_on_24_candidates (mean error +2.64,
                                                           allowed up to +2.33)
target mass with its covariance halved                     test_probability.py::test_target_mass_multiplies_
                                                           the_estimate_and_matches_monte_carlo
generic filter using the previous observation              test_system.py::test_generic_monte_carlo_
                                                           reproduces_the_rust_runs (both cases)
imaging noise omitted from the generic loop                the same
inclusion's stiffness ignored (manipulation FEM)           test_manipulation.py::test_the_inclusion_is_as_
                                                           stiff_as_heterogeneous_linear_elasticity
mu and lambda swapped (manipulation FEM)                   test_manipulation.py: the small/large gripper
                                                           motion tests, the inclusion test and the
                                                           affine patch's closed-form stress (all 3 F)
aim_inside_target returning the plan unchanged             test_planning_aim.py::test_aiming_inside_gains_
                                                           what_the_docs_say_on_the_default_scene (+0.0)
a per-stage draw reusing stage 0's: default draws          test_system.py::test_default_per_stage_draws_
                                                           are_new_every_stage
  the core's draws (its Python wrapper)                    test_system.py::test_the_needle_draws_are_the_
                                                           cores, test_generic_monte_carlo_... [per_stage]
NaN runs from the core's Monte Carlo instead of its error  test_hardening.py::test_a_monte_carlo_whose_
  (its Python wrapper)                                     feedback_overflows_is_a_runtime_error
generic filter using the previous observation, and         test_system_reference.py: the generic Monte
  imaging noise omitted from the generic loop (again)      Carlo's rate and states against the numpy
                                                           loop (both modes), the Drift figures (3 plans)
a per-stage actuation error or imaging noise reusing       test_system_reference.py: the draws
  stage 0's (default draws)                                uncorrelated and the Monte Carlo states (both
                                                           modes), the Drift figures; actuation: also the
                                                           draws' declared means and spreads
per-stage ln g reusing stage 0's (default draws)           test_system_reference.py: the draws
                                                           uncorrelated, the Monte Carlo states [per_stage]
B's sign flipped (generic finite differences)              test_system_reference.py: 14 of 18 tests (all
                                                           but the draws')
A transposed (generic finite differences)                  test_system_reference.py: the linearisation and
                                                           the gains of the sheared robot (the point
                                                           robot's A = I hides it)
augmented A transposed (lqgmp.persistent_model)            test_system_reference.py: the gains [persistent],
                                                           the Monte Carlo states [persistent], the Drift
                                                           figures
LQR cost-to-go with AᵀSBL's sign flipped (lqg), and        test_system_reference.py: the gains (4 cases),
  the Kalman prediction without process noise (lqg)        dlqr / dlqe, the Monte Carlo states, the Drift
                                                           figures
the open-loop estimate computed on the closed loop         test_experiments.py::test_open_loop_the_
  (constraints.plan_success_probability)                   deformation_model_plans_better_than_the_rigid_one
target mass with its covariance halved (constraints.       the same (rigid excess 24.2 points, deformable
  target_mass)                                             error 19.4)
a search cut by its time budget (tests/planned.py, a       first_candidates' own assertion (planned.py), in
  0.05 s budget)                                           every test that plans through it
the Drift page's 0.7195 rounded to 0.7200 (docs/systems)   test_system_reference.py::test_the_drift_example_
                                                           gives_the_pages_figures[2]
=========================================================  =================================================

Issue 30's (certified probabilities, needle_py.certification.certify), each planted once in the
worktree and seen failing (test_certification.py):

=========================================================  =================================================
fault                                                      failing test
=========================================================  =================================================
importance weights left uncorrected (log_weights 0: a      test_certified_estimate_agrees_with_plain_monte_
  biased proposal)                                         carlo[importance] (not [importance_control_
                                                           variate]: the control variate hides it),
                                                           test_the_default_certificate_is_unbiased_where_
                                                           the_weights_matter, test_every_batch_draws_anew,
                                                           and two more
the control variate's mean taken from the truncated        test_the_control_variates_mean_is_the_linear_
  estimate instead of the linear samples                   loops_not_the_estimators
draws reused across batches (every batch seeded by         test_every_batch_draws_anew (only it: the
  (seed, 0))                                               coverage and agreement tests pass)
stopping on a zero variance (the pseudo-runs removed,     test_small_first_batches_stop_early_and_the_
  FLOOR_RUNS = 0)                                          interval_still_covers (157 of 300 covered),
                                                           test_a_certificate_whose_runs_all_agree_...
pseudo-runs never replaced by the disagreements seen       test_a_rare_failure_is_not_held_to_the_pseudo_
  (for a relative width: a fixed floor)                    runs
pseudo-runs replaced by the disagreements seen for a       test_small_first_batches_stop_early_and_the_
  half-width too                                           interval_still_covers (168 of 300 covered)
3-D runs on chosen normals driven by twice the normals     test_system3.py::test_a_3d_certificate_agrees_
  (validation.montecarlo.run_chunk)                        with_plain_monte_carlo (0.254 against 0.467),
                                                           test_the_3d_linear_loop_agrees_... (73.8%)
the 3-D linear loop reading the initial error's            test_system3.py::test_the_3d_linear_loop_agrees_
  position normals for its heading (NeedleSystem3.         with_the_simulator_run_by_run (73.7% against
  draw_factors' L_0 columns permuted)                      the 90% asked; the certificate stays unbiased)
NeedleSystem3.draws_from_normals on twice the normals      test_system3.py: the core's runs against the
                                                           generic runs (both), the draw factors (both)
the core's 3-D runs on normals keeping one trajectory too  cargo: montecarlo3::runs_on_the_streams_normals_
  few                                                      are_the_streams_runs
a System's own normals map doubling the normals            test_certification.py::test_a_system_that_maps_
                                                           normals_itself_... (its own assertion)
=========================================================  =================================================

Issue 29's (the 3-D needle's LQG gains against python-control), each planted once in the worktree and
seen failing (test_system3.py::test_the_lqg_gains_of_a_straight_insertion_are_dlqr_and_dlqe):

=========================================================  =================================================
fault                                                      failing cases
=========================================================  =================================================
weights on ξ2 and ξ3 swapped (TRACKING_WEIGHTS_3D)         all 4, the LQR gains (0.58 relative)
control weights on δ and c1 swapped (CONTROL_WEIGHTS_3D)   all 4, the LQR gains (0.48)
B's curvature columns swapped (controller.uncertain_       all 4, the LQR gains
  linearization)
B's sign flipped (the same)                                all 4, the LQR gains (2)
process noise mapped through B instead of V (the same)     all 4, the Kalman gains (0.98)
the cost on the augmented parameters instead of x          [*-persistent], the LQR gains
  (controller.design_controller)
the world sensor's fitted H with its tip and target rows   [world-*], the Kalman gains
  swapped (controller.uncertain_linearization)
the tissue sensor's H with the tip's y and z swapped       [tissue-*], the Kalman gains
  (the same)
the core linearised for the other sensor (NeedleSystem3.   all 4, by the contract's own check in linearize
  linearize)                                               (a ValueError naming the sensor)
=========================================================  =================================================

V's two curvature columns swapped was planted too and passes, rightly: both curvature errors have the same
variance, so V M Vᵀ, all the filter sees, is unchanged.

Issue 29's planner in a coarsened tissue (test_planning_coarsened3d.py), each planted in a copy:

=========================================================  =================================================
fault                                                      failing test
=========================================================  =================================================
coarse cubes kept only where all their cubes are tissue    test_a_coarsened_mesh_covers_the_tissue_..., and
  (mesh3d._coarsened)                                      test_the_coarsened_tissue_ends_where_the_...
the scene's mesh not passed as the domain (Simulator3)     test_the_coarsened_tissue_ends_where_the_...
every replay kept (RrtPlanner3.exact_plan)                 test_a_plan_failing_in_the_scenes_tissue_...
no fresh tree after a refused plan (planner.search_plans)  test_a_plan_failing_in_the_scenes_tissue_...
=========================================================  =================================================

Issue 29's swept rule in 3-D and the start's mass (test_swept3d.py), each planted in a copy:

=========================================================  =================================================
fault                                                      failing test
=========================================================  =================================================
a segment's pair with the triangles' edges left out        test_closest_pairs_of_a_segment_and_triangles_...
  (geometry.closest_pairs_segment_triangles)               and test_a_cut_that_passes_..._points[True]
the sweep switched off (NeedleConstraints3)                test_a_cut_that_passes_..._points[True]
the start's mass left to the tangent (_with_start_mass)    test_the_start_beside_a_branching_obstacle_...
=========================================================  =================================================

Below the stated power of the tests that compare one plan with its Monte Carlo (computed from their
printed figures, not planted): the estimate x 1.04 on the manipulation plan (82.3% to 85.6% against
85.0% of 240 runs; detectable 13.5 points, test_manipulation.py) and on the deformation test's
deformable plan (0.715 to 0.744 against 0.712 of 1,500 runs; detectable 6.6 points);
test_probability.py catches it (above).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from needle_py import Scene, Simulator


@pytest.fixture(scope="session")
def scene() -> Scene:
    return Scene.default()


@pytest.fixture(scope="session")
def sim(scene: Scene) -> Simulator:
    return Simulator(scene)


@pytest.fixture(scope="session")
def small_suite(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[tuple[str, str, str]]]:
    """``experiments.suite`` on tests/suite_cases.py's two small scenes, run once per test run: its
    folder (tests read it and copy from it, never write to it) and the open-loop Monte Carlos the
    experiments ran, as (scene name, loop, plan id) in call order."""
    from needle_py.apps import experiments
    from needle_py.estimation.controller import plan_id
    from suite_cases import SEEDS, SETTINGS, two_small_scenes

    out = tmp_path_factory.mktemp("small-suite") / "suite"
    opened: list[tuple[str, str, str]] = []
    real = experiments.monte_carlo

    def recording(sim, plan, controller, *args, **kwargs):  # type: ignore[no-untyped-def]
        opened.append((sim.scene.name, kwargs.get("loop"), plan_id(plan.controls, plan.reduced)))
        return real(sim, plan, controller, *args, **kwargs)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(experiments, "monte_carlo", recording)
        experiments.suite(out, SETTINGS, scenes=two_small_scenes(), seeds=SEEDS)
    return out, opened
