//! Loads on the 3-D tissue (model §14, as §4 step 5 in 2-D): friction along the shaft as a line
//! load and the cutting force spread over the tip's kernel, as a load increment over the free
//! dofs scaled by 1/E. The counterpart of `loads`.

use crate::fem::Elasticity;
use crate::kernel3::Kernel3;
use crate::loads::{Rhs, GAUSS_2, MAX_QUADRATURE_PIECES};
use crate::tet::{distance as dist, TetMesh, Vec3};
use crate::tissue3::{MaterialPoint3, Tissue3};
use nalgebra::Vector3;

/// A load increment Δf over the free dofs, scaled by 1/E (K is linear in E).
pub(crate) struct LoadIncrement3<'a> {
    tissue: &'a Tissue3,
    el: &'a Elasticity<TetMesh>,
    u: &'a [f64],
    rhs: Rhs,
    scale: f64,
}

impl<'a> LoadIncrement3<'a> {
    pub(crate) fn new(
        tissue: &'a Tissue3,
        el: &'a Elasticity<TetMesh>,
        u: &'a [f64],
        youngs_modulus: f64,
    ) -> Self {
        Self {
            tissue,
            el,
            u,
            rhs: Rhs {
                values: vec![0.0; el.n_free()],
                touched: Vec::with_capacity(256),
            },
            scale: 1.0 / youngs_modulus,
        }
    }

    /// Adds (`sign` +1) or removes (−1) the friction μ_f (N per mm of world length) of shaft
    /// segment (a, b) along its world direction.
    pub(crate) fn friction(&mut self, a: &MaterialPoint3, b: &MaterialPoint3, mu: f64, sign: f64) {
        let scale = sign * self.scale;
        let (wa, wb) = (self.tissue.world(self.u, a), self.tissue.world(self.u, b));
        let chord = [wb[0] - wa[0], wb[1] - wa[1], wb[2] - wa[2]];
        if mu == 0.0 || chord.iter().all(|&x| x == 0.0) {
            return;
        }
        let total = chord.map(|x| mu * x);
        let m = ((dist(a.pos, b.pos) / self.tissue.quad_spacing()).ceil() as usize)
            .clamp(1, MAX_QUADRATURE_PIECES);
        for j in 0..m {
            for (x, w) in GAUSS_2 {
                let s = (j as f64 + x) / m as f64;
                let q = self
                    .tissue
                    .material_point([0, 1, 2].map(|k| a.pos[k] + s * (b.pos[k] - a.pos[k])));
                let f = w / m as f64;
                self.point(&q, total.map(|t| f * t), scale);
            }
        }
    }

    /// Adds (`sign` +1) or removes (−1) the cutting force F_c (N) at tip `p` along the world
    /// direction of material tangent `tau`, spread over the tip's kernel.
    pub(crate) fn cutting(
        &mut self,
        p: &MaterialPoint3,
        kernel: &Kernel3,
        tau: &Vector3<f64>,
        fc: f64,
        sign: f64,
    ) {
        let scale = sign * self.scale;
        if !p.inside() || fc == 0.0 {
            return;
        }
        let d = kernel.world_direction(self.tissue, self.u, tau);
        let force = [fc * d.x, fc * d.y, fc * d.z];
        let (mesh, free) = (self.tissue.mesh(), self.el.free_index());
        for e in &kernel.entries {
            for (k, &v) in mesh.tetrahedra[e.element].iter().enumerate() {
                for c in 0..3 {
                    let i = free[3 * v + c];
                    if i != usize::MAX {
                        self.rhs.add(i, scale * e.nodal[k] * force[c]);
                    }
                }
            }
        }
    }

    fn point(&mut self, p: &MaterialPoint3, force: Vec3, scale: f64) {
        if !p.inside() {
            return;
        }
        let tet = self.tissue.mesh().tetrahedra[p.element as usize];
        let free = self.el.free_index();
        for k in 0..4 {
            for c in 0..3 {
                let i = free[3 * tet[k] + c];
                if i != usize::MAX {
                    self.rhs.add(i, scale * p.weights[k] * force[c]);
                }
            }
        }
    }

    pub(crate) fn into_rhs(mut self) -> Rhs {
        self.rhs.touched.sort_unstable();
        self.rhs.touched.dedup();
        self.rhs
    }
}
