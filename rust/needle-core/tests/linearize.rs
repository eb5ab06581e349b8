//! The linearisation's one-step Jacobians (model §5) against central differences of the step
//! taken by hand here, with the core's steps.

mod common;

use common::prototype_scene;
use needle_core::linearize::{linearize, FD_STEPS};
use needle_core::observation::Sensor;
use needle_core::{Parameters, Simulator, State};

/// x after one unclamped full step from `y` with its reduced state moved to `x`.
fn step_from(sim: &Simulator, y: &State, x: [f64; 4], u: [f64; 2], s: &Parameters) -> [f64; 4] {
    let moved = sim.with_reduced_at(y, x, s).unwrap();
    sim.reduced(&sim.step_unclamped(&moved, u, s).unwrap().0)
}

/// Column `j` of a Jacobian (`got(i)`, row i) against (f₊ − f₋) / 2h, to round-off.
fn assert_column(name: &str, got: impl Fn(usize) -> f64, plus: [f64; 4], minus: [f64; 4], h: f64) {
    for i in 0..4 {
        let expected = (plus[i] - minus[i]) / (2.0 * h);
        let g = got(i);
        assert!(
            (g - expected).abs() <= 1e-12 * expected.abs().max(1.0),
            "{name}[{i}]: {g} vs {expected}"
        );
    }
}

#[test]
fn stage_jacobians_are_central_differences_of_the_step() {
    let sim = Simulator::new(prototype_scene(0.04, 6.0), false).unwrap();
    let s = sim.config().nominal;
    let controls = [[2.0, 0.5], [3.0, 0.5], [2.5, -0.8], [2.0, 1.0]];
    let (states, _) = sim.rollout(&sim.initial_state(), &controls, &[s]).unwrap();
    let lin = linearize(&sim, &states, &controls, &s, Sensor::Tissue, &FD_STEPS, None).unwrap();
    assert_eq!(lin.stages(), controls.len());
    let hx = [
        FD_STEPS.position,
        FD_STEPS.position,
        FD_STEPS.heading,
        FD_STEPS.length,
    ];
    let hu = [FD_STEPS.insertion, FD_STEPS.curvature];
    for (t, (&u, y)) in controls.iter().zip(&states).enumerate() {
        let x = sim.reduced(y);
        for (j, h) in hx.into_iter().enumerate() {
            let (mut xp, mut xm) = (x, x);
            xp[j] += h;
            xm[j] -= h;
            let (fp, fm) = (step_from(&sim, y, xp, u, &s), step_from(&sim, y, xm, u, &s));
            assert_column(&format!("A_{t}[.,{j}]"), |i| lin.a[t][(i, j)], fp, fm, h);
        }
        for (j, h) in hu.into_iter().enumerate() {
            let (mut up, mut um) = (u, u);
            up[j] += h;
            um[j] -= h;
            let step = |u| sim.reduced(&sim.step_unclamped(y, u, &s).unwrap().0);
            assert_column(
                &format!("B_{t}[.,{j}]"),
                |i| lin.b[t][(i, j)],
                step(up),
                step(um),
                h,
            );
        }
    }
    // A straight-ish needle: the tip's own coordinates carry over about one to one.
    assert!((lin.a[1][(0, 0)] - 1.0).abs() < 0.2 && (lin.a[1][(3, 3)] - 1.0).abs() < 0.2);
}
