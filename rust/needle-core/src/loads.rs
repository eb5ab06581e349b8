//! Loads on the tissue (model §4 step 5) and the incremental solve (step 6): friction along the
//! shaft as a line load, the cutting force spread over the kernel, and U + K̂(ν)⁻¹ Δf.

use crate::fem::Elasticity;
use crate::kernel::Kernel;
use crate::mesh::{norm, sub, Vec2};
use crate::sim::Simulator;
use crate::state::MaterialPoint;

/// Most quadrature pieces along one shaft segment.
const MAX_QUADRATURE_PIECES: usize = 1 << 16;

const GAUSS_2: [(f64, f64); 2] = [(0.211_324_865_405_187_1, 0.5), (0.788_675_134_594_812_9, 0.5)];

/// A load increment Δf over the free dofs, scaled by 1/E as the solve takes it (model §4 step 6:
/// K is linear in E, so one factor of K̂(ν) serves every E). `sign` adds (+1) or removes (−1) a load.
pub(crate) struct LoadIncrement<'a> {
    sim: &'a Simulator,
    el: &'a Elasticity,
    /// The displacement field the loads are evaluated in (world directions, kernel).
    u: &'a [f64],
    rhs: Rhs,
    scale: f64,
}

/// Δf over the free dofs and the dofs it touches (sorted, each once): a condensed step reads only
/// those, not all n_free entries.
#[derive(Debug, Clone, Default)]
pub struct Rhs {
    pub values: Vec<f64>,
    pub touched: Vec<usize>,
}

impl Rhs {
    fn add(&mut self, i: usize, v: f64) {
        self.values[i] += v;
        self.touched.push(i);
    }

    /// The touched dofs with their values, ascending, zeros left out.
    pub fn entries(&self) -> impl Iterator<Item = (usize, f64)> + '_ {
        self.touched
            .iter()
            .map(|&j| (j, self.values[j]))
            .filter(|&(_, v)| v != 0.0)
    }
}

impl<'a> LoadIncrement<'a> {
    pub(crate) fn new(sim: &'a Simulator, el: &'a Elasticity, u: &'a [f64], youngs_modulus: f64) -> Self {
        Self {
            sim,
            el,
            u,
            rhs: Rhs {
                values: vec![0.0; el.n_free()],
                touched: Vec::with_capacity(128),
            },
            scale: 1.0 / youngs_modulus,
        }
    }

    /// The friction μ_f of shaft segment (a, b).
    pub(crate) fn friction(&mut self, a: &MaterialPoint, b: &MaterialPoint, mu: f64, sign: f64) {
        self.sim.add_friction_load(
            &mut self.rhs,
            self.el.free_index(),
            self.u,
            a,
            b,
            mu,
            sign * self.scale,
        );
    }

    /// The cutting force F_c at tip `p` (its kernel `kernel`) with material heading `theta`.
    pub(crate) fn cutting(&mut self, p: &MaterialPoint, kernel: &Kernel, theta: f64, fc: f64, sign: f64) {
        self.sim.add_cutting_load(
            &mut self.rhs,
            self.el.free_index(),
            self.u,
            p,
            kernel,
            theta,
            fc,
            sign * self.scale,
        );
    }

    /// Δf over the free dofs, scaled by 1/E.
    pub(crate) fn into_rhs(mut self) -> Rhs {
        self.rhs.touched.sort_unstable();
        self.rhs.touched.dedup();
        self.rhs
    }
}

impl Simulator {
    /// Adds a point force (N/mm) at a material point to the free-dof load vector (scaled by 1/E).
    fn add_point_load(&self, rhs: &mut Rhs, free: &[usize], p: &MaterialPoint, force: Vec2, scale: f64) {
        if !p.inside() {
            return;
        }
        let tri = self.mesh.triangles[p.element as usize];
        for k in 0..3 {
            for c in 0..2 {
                let i = free[2 * tri[k] + c];
                if i != usize::MAX {
                    rhs.add(i, scale * p.weights[k] * force[c]);
                }
            }
        }
    }

    /// Adds the cutting force F_c along the world heading at tip `p`, spread over the kernel as
    /// a consistent body load (nodal shares ∫ N_i k / ∫ k).
    #[allow(clippy::too_many_arguments)]
    fn add_cutting_load(
        &self,
        rhs: &mut Rhs,
        free: &[usize],
        u: &[f64],
        p: &MaterialPoint,
        kernel: &Kernel,
        theta: f64,
        fc: f64,
        scale: f64,
    ) {
        if !p.inside() || fc == 0.0 {
            return;
        }
        let hw = kernel.world_heading(self, u, theta);
        let force = [fc * hw.cos(), fc * hw.sin()];
        for e in &kernel.entries {
            for (k, &v) in self.mesh.triangles[e.element].iter().enumerate() {
                for c in 0..2 {
                    let i = free[2 * v + c];
                    if i != usize::MAX {
                        rhs.add(i, scale * e.nodal[k] * force[c]);
                    }
                }
            }
        }
    }

    /// Adds the friction of shaft segment (a, b): μ_f per unit world length along the segment's
    /// world direction, a line load integrated with 2-point Gauss rules on sub-intervals.
    #[allow(clippy::too_many_arguments)]
    fn add_friction_load(
        &self,
        rhs: &mut Rhs,
        free: &[usize],
        u: &[f64],
        a: &MaterialPoint,
        b: &MaterialPoint,
        mu: f64,
        scale: f64,
    ) {
        let chord = sub(self.world(u, b), self.world(u, a));
        if mu == 0.0 || norm(chord) == 0.0 {
            return;
        }
        let total = [mu * chord[0], mu * chord[1]];
        // Capped: a segment is at most a step (a few mm) long; the cap only keeps absurd input from
        // looping for ever.
        let m =
            ((norm(sub(b.pos, a.pos)) / self.quad_spacing).ceil() as usize).clamp(1, MAX_QUADRATURE_PIECES);
        for j in 0..m {
            for (x, w) in GAUSS_2 {
                let s = (j as f64 + x) / m as f64;
                let q = self.material_point([
                    a.pos[0] + s * (b.pos[0] - a.pos[0]),
                    a.pos[1] + s * (b.pos[1] - a.pos[1]),
                ]);
                let f = w / m as f64;
                self.add_point_load(rhs, free, &q, [f * total[0], f * total[1]], scale);
            }
        }
    }
}
