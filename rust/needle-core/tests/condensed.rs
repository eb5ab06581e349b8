//! The condensed step (model §11) against the full step: the displacement field on the band, the
//! shaft and the flags after a rollout with other parameters and controls than the plan's.

mod common;

use common::{prototype_scene, s_curve};
use needle_core::condensed::{Band, TissueSolver};
use needle_core::Simulator;

#[test]
fn condensed_rollout_equals_the_full_one_on_the_band() {
    let sim = Simulator::new(prototype_scene(0.04, 4.0), false).unwrap();
    let nominal = sim.config().nominal;
    let plan = s_curve();
    let (states, _) = sim.rollout(&sim.initial_state(), &plan, &[nominal]).unwrap();
    let path: Vec<_> = states.last().unwrap().shaft.iter().map(|p| p.pos).collect();
    let band = Band::new(&sim, &path, &[], 5.0, nominal.poisson_ratio).unwrap();
    assert!(band.len() < 2 * sim.mesh().nodes.len());
    let mut s = nominal;
    s.youngs_modulus *= 1.2;
    s.friction *= 0.8;
    s.curvature_error = 3e-4;
    let start = sim.initial_state();
    let mut tissue = TissueSolver::condensed(&band, &sim, start.displacements.clone()).unwrap();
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
    assert!(TissueSolver::condensed(&band, &sim, sim.initial_state().displacements.clone()).is_err());
}
