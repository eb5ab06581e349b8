//! Perturbations of the 3-D reduced state inside a full state (model §14), as `perturbation` in 2-D.

use crate::error::{check_finite, invalid, Result};
use crate::kernel3::Kernel3;
use crate::loads3::LoadIncrement3;
use crate::needle3::{frame_with_deviation, Frame};
use crate::params::Parameters3;
use crate::sim3::{Simulator3, Trajectory3};
use crate::solver::TissueSolver;
use crate::state3::State3;
use crate::tet::{distance as dist, Vec3};
use std::sync::Arc;

impl Simulator3 {
    /// The state `y` with its reduced state replaced by `x` = (P_tip, ξ, L) against the frame
    /// `nominal` (R = R* exp([ξ]×), the chart of [`Simulator3::reduced`]): the tip's material point
    /// moves, the frame turns, L changes. As in 2-D the slack W − L between the shaft's world length
    /// and L is kept (the last cut is re-scaled) and, in deforming tissue, the loads of the moved tip
    /// replace the old ones by one incremental solve, so the perturbation is of the kind a step makes.
    pub fn with_reduced(&self, y: &State3, x: [f64; 7], nominal: &Frame, s: &Parameters3) -> Result<State3> {
        self.with_reduced_in(y, x, nominal, s, &mut self.full_trajectory())
    }

    /// [`with_reduced`](Self::with_reduced) with the displacement change solved by the trajectory's
    /// solver.
    pub fn with_reduced_in<S: TissueSolver<3>>(
        &self,
        y: &State3,
        x: [f64; 7],
        nominal: &Frame,
        s: &Parameters3,
        tissue: &mut Trajectory3<S>,
    ) -> Result<State3> {
        self.check_state(y)?;
        check_finite("x", &x)?;
        check_finite("nominal_frame", nominal.as_slice())?;
        self.check_reduced_in_reach(&x)?;
        s.validate()?;
        let mut z = y.clone();
        let k = z.shaft.len() - 1;
        let moved = self.material_point([x[0], x[1], x[2]]);
        let frame = frame_with_deviation(nominal, [x[3], x[4], x[5]]);
        let slack = self.needle_world_length(y) - y.inserted_length;
        if let (Some(el), true) = (self.tissue().elasticity(), k > 0) {
            let c = &s.common;
            let prev = y.shaft[k - 1];
            let solver = tissue.solver_mut();
            let rebuilt = solver.field_for(moved.pos, c.poisson_ratio)?;
            let disp = rebuilt.as_deref().unwrap_or(&y.displacements);
            let mut load = LoadIncrement3::new(self.tissue(), el, disp, c.youngs_modulus);
            load.friction(&prev, &moved, c.friction, 1.0);
            load.friction(&prev, &y.shaft[k], c.friction, -1.0);
            let kernel = |p| Kernel3::around(self.tissue(), p);
            load.cutting(
                &moved,
                &kernel(&moved),
                &frame.column(2).into_owned(),
                c.cutting_force,
                1.0,
            );
            load.cutting(
                &y.shaft[k],
                &kernel(&y.shaft[k]),
                &y.frame.column(2).into_owned(),
                c.cutting_force,
                -1.0,
            );
            if let Some(u) = solver.apply(disp, load.into_rhs(), c.poisson_ratio)? {
                z.displacements = Arc::new(u);
            }
        }
        z.shaft[k] = moved;
        z.frame = frame;
        z.inserted_length = x[6];
        if k > 0 {
            // Re-scale the last cut so the slack W − L is what it was.
            let u = &z.displacements[..];
            let prev = z.shaft[k - 1];
            let chord = dist(moved.pos, prev.pos);
            let world_chord = dist(self.world(u, &moved), self.world(u, &prev));
            let stretch = if chord > 0.0 { world_chord / chord } else { 1.0 };
            let others =
                self.needle_world_length(&z) - if chord > 0.0 { z.cuts[k - 1] * stretch } else { 0.0 };
            z.cuts[k - 1] = (x[6] + slack - others) / stretch;
        }
        Ok(z)
    }

    /// A reduced state within reach of the tissue: the tip no further outside the mesh's bounding
    /// box than its diagonal, |L| at most ten diagonals, |ξ| at most π (the chart's domain).
    fn check_reduced_in_reach(&self, x: &[f64; 7]) -> Result<()> {
        let nodes = &self.tissue().mesh().nodes;
        let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
        for p in nodes.iter() {
            for c in 0..3 {
                lo[c] = lo[c].min(p[c]);
                hi[c] = hi[c].max(p[c]);
            }
        }
        let diag = dist(lo, hi);
        let out: Vec3 = [0, 1, 2].map(|c| (lo[c] - x[c]).max(x[c] - hi[c]).max(0.0));
        let outside = dist(out, [0.0; 3]);
        if outside > diag {
            return Err(invalid(
                "x",
                format!(
                    "tip position ({}, {}, {}) is {outside:.3e} mm outside the tissue, more than its size ({diag:.3e} mm)",
                    x[0], x[1], x[2]
                ),
            ));
        }
        let angle = dist([x[3], x[4], x[5]], [0.0; 3]);
        if angle > std::f64::consts::PI {
            return Err(invalid(
                "x",
                format!("frame deviation |ξ| = {angle} rad is beyond π, outside the rotation vector's chart"),
            ));
        }
        if x[6].abs() > 10.0 * diag {
            return Err(invalid(
                "x",
                format!(
                    "inserted length {} is beyond ten times the tissue's size ({diag:.3e} mm)",
                    x[6]
                ),
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use crate::needle3::frame_deviation;
    use crate::sim3::tests::{nominal, simulator_with};

    #[test]
    fn the_reduced_state_of_a_perturbed_state_is_the_perturbation() {
        for rigid in [true, false] {
            let sim = simulator_with(rigid, 5.0, vec![]);
            let s = nominal();
            let mut y = sim.initial_state();
            for _ in 0..4 {
                y = sim.step(&y, [4.0, 0.3, -0.2], &s).unwrap().0;
            }
            let r = y.frame;
            let x0 = sim.reduced(&y, &r);
            let x = [
                x0[0] + 0.01,
                x0[1] - 0.02,
                x0[2] + 0.005,
                1e-3,
                -2e-3,
                5e-4,
                x0[6] + 0.01,
            ];
            let z = sim.with_reduced(&y, x, &r, &s).unwrap();
            let back = sim.reduced(&z, &r);
            for i in 0..7 {
                assert!(
                    (back[i] - x[i]).abs() < 1e-12,
                    "{rigid} {i}: {} vs {}",
                    back[i],
                    x[i]
                );
            }
            // The slack is kept: the world length minus L is unchanged.
            let before = sim.needle_world_length(&y) - y.inserted_length;
            let after = sim.needle_world_length(&z) - z.inserted_length;
            assert!(
                (before - after).abs() < 1e-9,
                "{rigid}: slack {before} -> {after}"
            );
            // Zero perturbation, the same state (to round-off in deforming tissue).
            let same = sim.with_reduced(&y, x0, &r, &s).unwrap();
            let d = frame_deviation(&y.frame, &same.frame);
            assert!(d.iter().all(|v| v.abs() < 1e-12));
            let du = same
                .displacements
                .iter()
                .zip(y.displacements.iter())
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            assert!(du < 1e-9, "{rigid}: displacements moved by {du}");
        }
    }

    #[test]
    fn a_perturbation_out_of_reach_is_refused() {
        let sim = simulator_with(true, 10.0, vec![]);
        let (y, s) = (sim.initial_state(), nominal());
        let r = y.frame;
        let x0 = sim.reduced(&y, &r);
        for (i, v) in [(0, 1e9), (3, 4.0), (6, 1e9), (1, f64::NAN)] {
            let mut x = x0;
            x[i] = v;
            let err = sim.with_reduced(&y, x, &r, &s).unwrap_err().to_string();
            assert!(err.contains("x"), "{err}");
        }
    }
}
