//! The condensed step (model §11) against the full step: the displacement field on the band, the
//! shaft and the flags after a rollout with other parameters and controls than the plan's.

mod common;

use common::{prototype_scene, s_curve};
use needle_core::condensed::{Band, CondensedSolver};
use needle_core::{Simulator, State, Trajectory};

/// The S-curve's nominal states (the start and after each stage) and the band of 5 mm around its shaft.
fn s_curve_band(sim: &Simulator) -> (Vec<State>, Band) {
    let nominal = sim.config().nominal;
    let (states, _) = sim.rollout(&sim.initial_state(), &s_curve(), &[nominal]).unwrap();
    let path: Vec<_> = states.last().unwrap().shaft.iter().map(|p| p.pos).collect();
    let band = Band::new(sim, &path, &[], 5.0, nominal.poisson_ratio).unwrap();
    (states, band)
}

#[test]
fn condensed_rollout_equals_the_full_one_on_the_band() {
    let sim = Simulator::new(prototype_scene(0.04, 4.0), false).unwrap();
    let nominal = sim.config().nominal;
    let plan = s_curve();
    let (_, band) = s_curve_band(&sim);
    assert!(band.len() < 2 * sim.mesh().nodes.len());
    let mut s = nominal;
    s.youngs_modulus *= 1.2;
    s.friction *= 0.8;
    s.curvature_error = 3e-4;
    let start = sim.initial_state();
    let mut tissue =
        Trajectory::new(CondensedSolver::new(Some(&band), &sim, start.displacements.clone()).unwrap());
    let (mut full, mut cond) = (start.clone(), start);
    for u in &plan {
        let u = [u[0] * 1.02, u[1] * 0.97];
        full = sim.step(&full, u, &s).unwrap().0;
        cond = sim.step_in(&cond, u, &s, &mut tissue).unwrap().0;
    }
    assert!(!tissue.fell_back());
    let scale = full.displacements.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    for &g in band.dofs() {
        assert!(
            (full.displacements[g] - cond.displacements[g]).abs() <= 1e-12 * scale,
            "dof {g}"
        );
    }
    for (a, b) in full.shaft.iter().zip(&cond.shaft) {
        assert!((a.pos[0] - b.pos[0]).abs() < 1e-10 && (a.pos[1] - b.pos[1]).abs() < 1e-10);
    }
    assert_eq!(
        (full.collided, full.exited, full.reached),
        (cond.collided, cond.exited, cond.reached)
    );
}

#[test]
fn a_band_of_width_zero_or_of_another_simulator_is_rejected() {
    let sim = Simulator::new(prototype_scene(0.04, 8.0), false).unwrap();
    let nu = sim.config().nominal.poisson_ratio;
    assert!(Band::new(&sim, &[[0.0, 40.0]], &[], 0.0, nu).is_err());
    assert!(Band::new(&sim, &[[0.0, 40.0]], &[], f64::NAN, nu).is_err());
    let other = Simulator::new(prototype_scene(0.05, 8.0), false).unwrap();
    let band = Band::new(&other, &[[0.0, 40.0], [50.0, 40.0]], &[], 2.0, nu).unwrap();
    assert!(CondensedSolver::new(Some(&band), &sim, sim.initial_state().displacements.clone()).is_err());
}

/// |a − b| <= 1e-12 · scale, elementwise, naming what differs.
fn assert_close(what: &str, a: &[f64], b: &[f64], scale: f64) {
    assert_eq!(a.len(), b.len(), "{what}: lengths");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!((x - y).abs() <= 1e-12 * scale, "{what}[{i}]: {x} vs {y}");
    }
}

#[test]
fn condensed_steps_equal_full_steps_at_every_stage_of_a_plan() {
    // Every stage of the S-curve (two curvature stages), in other parameters than the band's plan
    // and with the start perturbed: the reduced state, the cuts and U on the band to round-off.
    let sim = Simulator::new(prototype_scene(0.04, 4.0), false).unwrap();
    let nominal = sim.config().nominal;
    let plan = s_curve();
    let (states, band) = s_curve_band(&sim);
    let mut s = nominal;
    s.cutting_force *= 1.3;
    s.insertion_error = 0.02;
    let start = states[4].clone();
    let mut x = sim.reduced(&start);
    x[1] += 0.2;
    x[2] -= 0.01;
    let mut full_tissue = sim.full_trajectory();
    let mut tissue =
        Trajectory::new(CondensedSolver::new(Some(&band), &sim, start.displacements.clone()).unwrap());
    let mut full = sim.with_reduced_in(&start, x, &s, &mut full_tissue).unwrap();
    let mut cond = sim.with_reduced_in(&start, x, &s, &mut tissue).unwrap();
    let scale = 100.0;
    for (t, u) in plan[4..].iter().enumerate() {
        let u = [u[0] * 0.95, u[1] * 0.9];
        full = sim.step_in(&full, u, &s, &mut full_tissue).unwrap().0;
        cond = sim.step_in(&cond, u, &s, &mut tissue).unwrap().0;
        assert_close(
            &format!("x at stage {t}"),
            &sim.reduced(&full),
            &sim.reduced(&cond),
            scale,
        );
        assert_close(&format!("cuts at stage {t}"), &full.cuts, &cond.cuts, scale);
        let u_max = full.displacements.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let on_band = |y: &State| {
            band.dofs()
                .iter()
                .map(|&g| y.displacements[g])
                .collect::<Vec<_>>()
        };
        assert_close(
            &format!("U at stage {t}"),
            &on_band(&full),
            &on_band(&cond),
            u_max,
        );
        assert_eq!(sim.outcome(&full), sim.outcome(&cond), "stage {t}");
    }
    assert!(!tissue.fell_back() && !full_tissue.fell_back());
}

#[test]
fn growing_band_children_equal_full_children() {
    // Two expansions on a growing band (the second from a partial child) against full steps.
    let sim = Simulator::new(prototype_scene(0.04, 4.0), false).unwrap();
    let s = sim.config().nominal;
    let band = needle_core::growing::GrowingBand::new(&sim, 1 << 26).unwrap();
    let controls = [[2.0, -1.0], [3.0, 0.0], [4.0, 0.7]];
    let root = sim
        .rollout(&sim.initial_state(), &s_curve()[..3], &[s])
        .unwrap()
        .0[3]
        .clone();
    let on_band = band.expand(&sim, &root, &controls, &s).unwrap();
    let full = sim.expand(&root, &controls, &s).unwrap();
    let grandchildren = band.expand(&sim, &on_band[1].state, &controls, &s).unwrap();
    let full_grandchildren = sim.expand(&full[1].state, &controls, &s).unwrap();
    for (a, b) in on_band
        .iter()
        .chain(&grandchildren)
        .zip(full.iter().chain(&full_grandchildren))
    {
        assert!(a.state.partial.is_some());
        assert_close("x", &sim.reduced(&a.state), &sim.reduced(&b.state), 100.0);
        assert_close("tip pose", &a.tip_pose, &b.tip_pose, 100.0);
        assert_close("cuts", &a.state.cuts, &b.state.cuts, 100.0);
    }
}
