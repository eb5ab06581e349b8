//! Perturbations of the reduced state inside a full state (model §5).

use crate::error::{check_finite, invalid, Result};
use crate::kernel::Kernel;
use crate::loads::LoadIncrement;
use crate::mesh::{bounding_box, norm, sub};
use crate::params::Parameters;
use crate::sim::{Simulator, Trajectory};
use crate::solver::TissueSolver;
use crate::state::State;
use std::sync::Arc;

impl Simulator {
    /// The state `y` with its reduced state replaced by `x` = (P_tip, Θ, L), the perturbations of
    /// model §5: the tip's material point moves, Θ turns τ, L changes L.
    ///
    /// What the next cut sees is the slack W − L between the shaft's world length and L. A real
    /// step leaves no slack in rigid tissue (W = L after each cut) and only the deformation
    /// increment's in deforming tissue, so a perturbation keeps the slack as it was: moving the
    /// tip re-scales the last cut so W is unchanged, and a change of L lengthens the last cut by
    /// as much in the world. Perturbations then stay of the kind the dynamics produce, and the
    /// product of one-step Jacobians follows the simulator (putting the tangential part of a tip
    /// move into the slack instead is not preserved by the dynamics, because the tangent turns by
    /// κℓ every stage: Π A then drifts by ~50% over 17 stages).
    pub fn with_reduced(&self, y: &State, x: [f64; 4]) -> Result<State> {
        self.with_reduced_at(y, x, &self.config.nominal)
    }

    /// [`with_reduced`](Self::with_reduced) in tissue with parameters `s`. In deforming tissue the
    /// displacement field follows the tip: the loads of the moved tip replace the old ones (the
    /// incremental solve of a step), so the tip does not sit off the dent its own cutting force
    /// makes, a state no step produces.
    pub fn with_reduced_at(&self, y: &State, x: [f64; 4], s: &Parameters) -> Result<State> {
        self.with_reduced_in(y, x, s, &mut self.full_trajectory())
    }

    /// [`with_reduced_at`](Self::with_reduced_at) with the displacement change solved by the
    /// trajectory's solver.
    pub fn with_reduced_in<S: TissueSolver>(
        &self,
        y: &State,
        x: [f64; 4],
        s: &Parameters,
        tissue: &mut Trajectory<S>,
    ) -> Result<State> {
        self.check_state(y)?;
        check_finite("x", &x)?;
        self.check_reduced_in_reach(x)?;
        s.validate()?;
        let mut z = y.clone();
        let k = z.shaft.len() - 1;
        let moved = self.material_point([x[0], x[1]]);
        let slack = self.needle_world_length(y) - y.inserted_length;
        if let (Some(el), true) = (self.elasticity(), k > 0) {
            let prev = y.shaft[k - 1];
            let solver = tissue.solver_mut();
            let rebuilt = solver.field_for(moved.pos, s.poisson_ratio)?;
            let disp = rebuilt.as_deref().unwrap_or(&y.displacements);
            let mut load = LoadIncrement::new(&self.tissue, el, disp, s.youngs_modulus);
            load.friction(&prev, &moved, s.friction, 1.0);
            load.friction(&prev, &y.shaft[k], s.friction, -1.0);
            let kernel = |p| Kernel::around(&self.tissue, p);
            load.cutting(&moved, &kernel(&moved), x[2], s.cutting_force, 1.0);
            load.cutting(
                &y.shaft[k],
                &kernel(&y.shaft[k]),
                y.heading,
                s.cutting_force,
                -1.0,
            );
            // A perturbation is never taken on a growing band, whose increments stay pending.
            if let Some(u) = solver.apply(disp, load.into_rhs(), s.poisson_ratio)? {
                z.displacements = Arc::new(u);
            }
        }
        z.shaft[k] = moved;
        z.heading = x[2];
        z.inserted_length = x[3];
        if k > 0 {
            // Re-scale the last cut so the slack W − L is what it was.
            let u = &z.displacements[..];
            let prev = z.shaft[k - 1];
            let chord = norm(sub(moved.pos, prev.pos));
            let others = self.needle_world_length(&z)
                - if chord > 0.0 {
                    z.cuts[k - 1] * norm(sub(self.world(u, &moved), self.world(u, &prev))) / chord
                } else {
                    0.0
                };
            let stretch = if chord > 0.0 {
                norm(sub(self.world(u, &moved), self.world(u, &prev))) / chord
            } else {
                1.0
            };
            z.cuts[k - 1] = (x[3] + slack - others) / stretch;
        }
        Ok(z)
    }

    /// A reduced state within reach of the tissue: the tip no further outside the mesh's bounding
    /// box than its diagonal, |L| at most ten diagonals. Perturbations are tiny; a tip at 1e300 mm
    /// would make the friction quadrature along the moved segment loop for ever.
    fn check_reduced_in_reach(&self, x: [f64; 4]) -> Result<()> {
        let [lo, hi] = bounding_box(&self.mesh().nodes);
        let diag = (hi[0] - lo[0]).hypot(hi[1] - lo[1]);
        let outside = (lo[0] - x[0])
            .max(x[0] - hi[0])
            .max(0.0)
            .hypot((lo[1] - x[1]).max(x[1] - hi[1]).max(0.0));
        if outside > diag {
            return Err(invalid("x", format!("tip position ({}, {}) is {outside:.3e} mm outside the tissue, more than its size ({diag:.3e} mm)", x[0], x[1])));
        }
        if x[3].abs() > 10.0 * diag {
            return Err(invalid(
                "x",
                format!(
                    "inserted length {} is beyond ten times the tissue's size ({diag:.3e} mm)",
                    x[3]
                ),
            ));
        }
        Ok(())
    }
}
