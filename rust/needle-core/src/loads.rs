//! Loads on the tissue (DESIGN §4 step 5) and the incremental solve (step 6): friction along the
//! shaft as a line load, the cutting force spread over the kernel, and U + K̂(ν)⁻¹ Δf.

use crate::error::Result;
use crate::fem::Elasticity;
use crate::mesh::{norm, sub, Vec2};
use crate::sim::Simulator;
use crate::state::MaterialPoint;

/// Most quadrature pieces along one shaft segment.
const MAX_QUADRATURE_PIECES: usize = 1 << 16;

const GAUSS_2: [(f64, f64); 2] = [(0.211_324_865_405_187_1, 0.5), (0.788_675_134_594_812_9, 0.5)];

impl Simulator {
    /// Adds a point force (N/mm) at a material point to the free-dof load vector (scaled by 1/E).
    fn add_point_load(&self, rhs: &mut [f64], free: &[usize], p: &MaterialPoint, force: Vec2, scale: f64) {
        if !p.inside() {
            return;
        }
        let tri = self.mesh.triangles[p.element as usize];
        for k in 0..3 {
            for c in 0..2 {
                let i = free[2 * tri[k] + c];
                if i != usize::MAX {
                    rhs[i] += scale * p.weights[k] * force[c];
                }
            }
        }
    }

    /// Adds the cutting force F_c along the world heading at tip `p`, spread over the kernel as
    /// a consistent body load (nodal shares ∫ N_i k / ∫ k).
    pub(crate) fn add_cutting_load(&self, rhs: &mut [f64], free: &[usize], u: &[f64], p: &MaterialPoint, theta: f64, fc: f64, scale: f64) {
        if !p.inside() || fc == 0.0 {
            return;
        }
        let hw = self.world_heading(u, p, theta);
        let force = [fc * hw.cos(), fc * hw.sin()];
        let (mut near, mut ws) = (Vec::new(), Vec::new());
        self.kernel(p, &mut near, &mut ws);
        for e in &ws {
            for (k, &v) in self.mesh.triangles[e.element].iter().enumerate() {
                for c in 0..2 {
                    let i = free[2 * v + c];
                    if i != usize::MAX {
                        rhs[i] += scale * e.nodal[k] * force[c];
                    }
                }
            }
        }
    }

    /// Adds the friction of shaft segment (a, b): μ_f per unit world length along the segment's
    /// world direction, a line load integrated with 2-point Gauss rules on sub-intervals.
    pub(crate) fn add_friction_load(&self, rhs: &mut [f64], free: &[usize], u: &[f64], a: &MaterialPoint, b: &MaterialPoint, mu: f64, scale: f64) {
        let chord = sub(self.world(u, b), self.world(u, a));
        if mu == 0.0 || norm(chord) == 0.0 {
            return;
        }
        let total = [mu * chord[0], mu * chord[1]];
        // Capped: a segment is at most a step (a few mm) long; the cap only keeps absurd input from
        // looping for ever.
        let m = ((norm(sub(b.pos, a.pos)) / self.quad_spacing).ceil() as usize).clamp(1, MAX_QUADRATURE_PIECES);
        for j in 0..m {
            for (x, w) in GAUSS_2 {
                let s = (j as f64 + x) / m as f64;
                let q = self.material_point([a.pos[0] + s * (b.pos[0] - a.pos[0]), a.pos[1] + s * (b.pos[1] - a.pos[1])]);
                let f = w / m as f64;
                self.add_point_load(rhs, free, &q, [f * total[0], f * total[1]], scale);
            }
        }
    }

    /// U + K̂(ν)⁻¹ rhs, with `rhs` the load increment over the free dofs already scaled by 1/E.
    pub(crate) fn add_increment(el: &Elasticity, u: &[f64], mut rhs: Vec<f64>, nu: f64) -> Result<Vec<f64>> {
        el.solve_free_in_place(nu, &mut rhs)?;
        let mut new_u = u.to_vec();
        for (g, &i) in el.free_index().iter().enumerate() {
            if i != usize::MAX {
                new_u[g] += rhs[i];
            }
        }
        Ok(new_u)
    }
}
