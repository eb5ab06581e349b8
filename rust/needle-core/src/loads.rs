//! Loads on the tissue (model §4 step 5) and the incremental solve (step 6): friction along the
//! shaft as a line load, the cutting force spread over the kernel, and U + K̂(ν)⁻¹ Δf.

use crate::fem::Elasticity;
use crate::kernel::Kernel;
use crate::mesh::{norm, sub, Vec2};
use crate::state::MaterialPoint;
use crate::tissue::Tissue;

/// Most quadrature pieces along one shaft segment.
pub(crate) const MAX_QUADRATURE_PIECES: usize = 1 << 16;

pub(crate) const GAUSS_2: [(f64, f64); 2] = [(0.211_324_865_405_187_1, 0.5), (0.788_675_134_594_812_9, 0.5)];

/// A load increment Δf over the free dofs, scaled by 1/E as the solve takes it (model §4 step 6:
/// K is linear in E, so one factor of K̂(ν) serves every E). `sign` adds (+1) or removes (−1) a load.
pub(crate) struct LoadIncrement<'a> {
    tissue: &'a Tissue,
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
    pub(crate) fn add(&mut self, i: usize, v: f64) {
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
    pub(crate) fn new(tissue: &'a Tissue, el: &'a Elasticity, u: &'a [f64], youngs_modulus: f64) -> Self {
        Self {
            tissue,
            el,
            u,
            rhs: Rhs {
                values: vec![0.0; el.n_free()],
                touched: Vec::with_capacity(128),
            },
            scale: 1.0 / youngs_modulus,
        }
    }

    /// Adds (`sign` +1) or removes (−1) the friction μ_f (N/mm per mm of world length) of shaft
    /// segment (a, b) along its world direction: a line load integrated with 2-point Gauss rules on
    /// sub-intervals.
    pub(crate) fn friction(&mut self, a: &MaterialPoint, b: &MaterialPoint, mu: f64, sign: f64) {
        let scale = sign * self.scale;
        let chord = sub(self.tissue.world(self.u, b), self.tissue.world(self.u, a));
        if mu == 0.0 || norm(chord) == 0.0 {
            return;
        }
        let total = [mu * chord[0], mu * chord[1]];
        // Capped: a segment is at most a step (a few mm) long; the cap only keeps absurd input from
        // looping for ever.
        let m = ((norm(sub(b.pos, a.pos)) / self.tissue.quad_spacing()).ceil() as usize)
            .clamp(1, MAX_QUADRATURE_PIECES);
        for j in 0..m {
            for (x, w) in GAUSS_2 {
                let s = (j as f64 + x) / m as f64;
                let q = self.tissue.material_point([
                    a.pos[0] + s * (b.pos[0] - a.pos[0]),
                    a.pos[1] + s * (b.pos[1] - a.pos[1]),
                ]);
                let f = w / m as f64;
                self.point(&q, [f * total[0], f * total[1]], scale);
            }
        }
    }

    /// Adds (`sign` +1) or removes (−1) the cutting force F_c (N/mm) at tip `p` along the world
    /// heading of material heading `theta`, spread over the tip's kernel `kernel` as a consistent
    /// body load (nodal shares ∫ N_i k / ∫ k).
    pub(crate) fn cutting(&mut self, p: &MaterialPoint, kernel: &Kernel, theta: f64, fc: f64, sign: f64) {
        let scale = sign * self.scale;
        if !p.inside() || fc == 0.0 {
            return;
        }
        let hw = kernel.world_heading(self.tissue, self.u, theta);
        let force = [fc * hw.cos(), fc * hw.sin()];
        let (mesh, free) = (self.tissue.mesh(), self.el.free_index());
        for e in &kernel.entries {
            for (k, &v) in mesh.triangles[e.element].iter().enumerate() {
                for c in 0..2 {
                    let i = free[2 * v + c];
                    if i != usize::MAX {
                        self.rhs.add(i, scale * e.nodal[k] * force[c]);
                    }
                }
            }
        }
    }

    /// Adds a point force (N/mm) at a material point, times `scale`.
    fn point(&mut self, p: &MaterialPoint, force: Vec2, scale: f64) {
        if !p.inside() {
            return;
        }
        let tri = self.tissue.mesh().triangles[p.element as usize];
        let free = self.el.free_index();
        for k in 0..3 {
            for c in 0..2 {
                let i = free[2 * tri[k] + c];
                if i != usize::MAX {
                    self.rhs.add(i, scale * p.weights[k] * force[c]);
                }
            }
        }
    }

    /// Δf over the free dofs, scaled by 1/E.
    pub(crate) fn into_rhs(mut self) -> Rhs {
        self.rhs.touched.sort_unstable();
        self.rhs.touched.dedup();
        self.rhs
    }
}
