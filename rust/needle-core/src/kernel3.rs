//! The smooth kernel around the 3-D tip (model §14): it spreads the cutting force over the
//! tetrahedra near the tip and averages the deformation gradient F̄ there (a point load is even
//! more singular in 3-D than in 2-D). The counterpart of `kernel`.

use crate::kernel::bump;
use crate::tet::distance;
use crate::tissue3::{MaterialPoint3, Tissue3};
use nalgebra::{Matrix3, Vector3};

/// One tetrahedron's share of the kernel.
#[derive(Debug, Clone, Copy)]
pub(crate) struct KernelEntry3 {
    pub(crate) element: usize,
    /// ∫_e k / ∫ k.
    pub(crate) weight: f64,
    /// ∫_e N_i k / ∫ k for the tetrahedron's four nodes.
    pub(crate) nodal: [f64; 4],
}

/// Barycentric points and weights (summing to 1) of the 4-point degree-2 rule on each of the 8
/// tetrahedra of one midpoint refinement: 32 points.
static KERNEL_RULE_3: std::sync::LazyLock<Vec<([f64; 4], f64)>> = std::sync::LazyLock::new(|| {
    let (a, b) = (0.585_410_196_624_968_5, 0.138_196_601_125_010_5);
    let base = [[a, b, b, b], [b, a, b, b], [b, b, a, b], [b, b, b, a]];
    let e = |i: usize| {
        let mut v = [0.0; 4];
        v[i] = 1.0;
        v
    };
    let m = |i: usize, j: usize| {
        let mut v = [0.0; 4];
        v[i] = 0.5;
        v[j] = 0.5;
        v
    };
    // Bey's refinement: four corner tetrahedra and the inner octahedron cut along m02–m13.
    let subs = [
        [e(0), m(0, 1), m(0, 2), m(0, 3)],
        [m(0, 1), e(1), m(1, 2), m(1, 3)],
        [m(0, 2), m(1, 2), e(2), m(2, 3)],
        [m(0, 3), m(1, 3), m(2, 3), e(3)],
        [m(0, 2), m(1, 3), m(0, 1), m(0, 3)],
        [m(0, 2), m(1, 3), m(0, 3), m(2, 3)],
        [m(0, 2), m(1, 3), m(2, 3), m(1, 2)],
        [m(0, 2), m(1, 3), m(1, 2), m(0, 1)],
    ];
    let mut rule = Vec::with_capacity(32);
    for sub in subs {
        for l in base {
            let p = [0, 1, 2, 3].map(|i| (0..4).map(|k| l[k] * sub[k][i]).sum::<f64>());
            rule.push((p, 1.0 / 32.0));
        }
    }
    rule
});

/// The kernel around one material point.
#[derive(Debug, Clone, Default)]
pub struct Kernel3 {
    pub(crate) entries: Vec<KernelEntry3>,
}

impl Kernel3 {
    /// The kernel around `p` (empty in rigid tissue, where nothing reads it).
    pub(crate) fn around(tissue: &Tissue3, p: &MaterialPoint3) -> Self {
        let mut k = Self::default();
        if tissue.is_rigid() {
            return k;
        }
        let (mesh, rc) = (tissue.mesh(), tissue.kernel_radius());
        let mut near = Vec::new();
        tissue.tetrahedra_near(p.pos, rc, &mut near);
        let mut total = 0.0;
        for &t in &near {
            let v = mesh.tetrahedra[t].map(|i| mesh.nodes[i]);
            // The boxes near p hold about twice the ball's tetrahedra: one whose centroid ball
            // lies beyond r_c has bump 0 at every point (skipping it changes no bit).
            let c: [f64; 3] = std::array::from_fn(|k| 0.25 * (v[0][k] + v[1][k] + v[2][k] + v[3][k]));
            let reach = v.iter().map(|x| distance(*x, c)).fold(0.0, f64::max);
            if distance(c, p.pos) - reach > rc * (1.0 + 1e-9) {
                continue;
            }
            let mut e = KernelEntry3 {
                element: t,
                weight: 0.0,
                nodal: [0.0; 4],
            };
            for &(b, w) in KERNEL_RULE_3.iter() {
                let r2: f64 = (0..3)
                    .map(|c| ((0..4).map(|i| b[i] * v[i][c]).sum::<f64>() - p.pos[c]).powi(2))
                    .sum();
                let kw = w * bump(r2 / (rc * rc));
                e.weight += kw;
                for (n, bi) in e.nodal.iter_mut().zip(b) {
                    *n += kw * bi;
                }
            }
            let vol = mesh.volumes[t];
            e.weight *= vol;
            e.nodal.iter_mut().for_each(|x| *x *= vol);
            if e.weight > 0.0 {
                total += e.weight;
                k.entries.push(e);
            }
        }
        if total == 0.0 {
            k.entries.clear();
            if p.inside() {
                k.entries.push(KernelEntry3 {
                    element: p.element as usize,
                    weight: 1.0,
                    nodal: p.weights,
                });
            }
            return k;
        }
        for e in &mut k.entries {
            e.weight /= total;
            e.nodal.iter_mut().for_each(|x| *x /= total);
        }
        k
    }

    /// F̄ = I + ∇U averaged over the kernel.
    pub(crate) fn mean_deformation_gradient(&self, tissue: &Tissue3, u: &[f64]) -> Matrix3<f64> {
        let mut f = Matrix3::identity();
        if u.is_empty() {
            return f;
        }
        for e in &self.entries {
            let g = tissue.displacement_gradient(e.element, u);
            for r in 0..3 {
                for c in 0..3 {
                    f[(r, c)] += e.weight * g[r][c];
                }
            }
        }
        f
    }

    /// The world direction F̄τ / |F̄τ| of material tangent `tau` (unit).
    pub(crate) fn world_direction(&self, tissue: &Tissue3, u: &[f64], tau: &Vector3<f64>) -> Vector3<f64> {
        let ft = self.mean_deformation_gradient(tissue, u) * tau;
        let n = ft.norm();
        if n > 0.0 {
            ft / n
        } else {
            *tau
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tissue3::tests::block;
    use std::sync::Arc;

    #[test]
    fn the_rule_integrates_quadratics_exactly() {
        // ∫ λ0² over the unit simplex / its volume = 2!·2!/(2+3)!·3! = 1/10; ∫ λ0 λ1 ... = 1/20.
        let s: f64 = KERNEL_RULE_3.iter().map(|(b, w)| w * b[0] * b[0]).sum();
        let c: f64 = KERNEL_RULE_3.iter().map(|(b, w)| w * b[0] * b[1]).sum();
        let one: f64 = KERNEL_RULE_3.iter().map(|(_, w)| w).sum();
        assert!((s - 0.1).abs() < 1e-15 && (c - 0.05).abs() < 1e-15 && (one - 1.0).abs() < 1e-15);
    }

    #[test]
    fn the_kernel_is_a_partition_of_unity_that_reads_a_linear_field_exactly() {
        let mesh = block([6.0, 6.0, 6.0], 1.0);
        // Held on x = 0 (the readings do not depend on which dofs are held).
        let held = (0..mesh.nodes.len())
            .filter(|&i| mesh.nodes[i][0] == 0.0)
            .flat_map(|i| [3 * i, 3 * i + 1, 3 * i + 2])
            .collect();
        let tissue = Tissue3::new(Arc::new(mesh), held, false, 1.5).unwrap();
        let p = tissue.material_point([3.1, 2.9, 3.05]);
        let k = Kernel3::around(&tissue, &p);
        assert!(k.entries.len() > 20);
        let total: f64 = k.entries.iter().map(|e| e.weight).sum();
        let nodal: f64 = k.entries.iter().flat_map(|e| e.nodal).sum();
        assert!((total - 1.0).abs() < 1e-14 && (nodal - 1.0).abs() < 1e-14);
        let a = [[0.01, -0.02, 0.005], [0.003, 0.02, -0.01], [-0.007, 0.004, 0.015]];
        let u: Vec<f64> = tissue
            .mesh()
            .nodes
            .iter()
            .flat_map(|q| (0..3).map(move |r| (0..3).map(|c| a[r][c] * q[c]).sum::<f64>()))
            .collect();
        let f = k.mean_deformation_gradient(&tissue, &u);
        for r in 0..3 {
            for c in 0..3 {
                let exact = a[r][c] + if r == c { 1.0 } else { 0.0 };
                assert!((f[(r, c)] - exact).abs() < 1e-14);
            }
        }
    }
}
