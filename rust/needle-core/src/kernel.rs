//! The smooth kernel around the tip (model §4 steps 5 and 7): it spreads the cutting force over
//! the triangles near the tip and averages the deformation gradient F̄ there, so neither depends on
//! the mesh (a point load is singular in 2D).

use crate::fem::displacement_gradient;
use crate::state::MaterialPoint;
use crate::tissue::Tissue;

pub(crate) fn bump(r2_over_rc2: f64) -> f64 {
    // C² compact bump (1 − r²/r_c²)³: loads and averages vary smoothly as the tip moves.
    let q = 1.0 - r2_over_rc2;
    if q > 0.0 {
        q * q * q
    } else {
        0.0
    }
}

/// One triangle's share of the cutting kernel.
#[derive(Debug, Clone, Copy)]
pub(crate) struct KernelEntry {
    pub(crate) element: usize,
    /// ∫_e k / ∫ k.
    pub(crate) weight: f64,
    /// ∫_e N_i k / ∫ k for the triangle's three nodes.
    pub(crate) nodal: [f64; 3],
}

/// Barycentric points and weights (summing to 1) of the 7-point degree-5 Dunavant rule applied
/// on the four midpoint sub-triangles: 28 points.
static KERNEL_RULE: std::sync::LazyLock<Vec<([f64; 3], f64)>> = std::sync::LazyLock::new(|| {
    let (a1, b1, w1) = (
        0.059_715_871_789_770,
        0.470_142_064_105_115,
        0.132_394_152_788_506,
    );
    let (a2, b2, w2) = (
        0.797_426_985_353_087,
        0.101_286_507_323_456,
        0.125_939_180_544_827,
    );
    let mut base = vec![([1.0 / 3.0; 3], 0.225)];
    for (a, b, w) in [(a1, b1, w1), (a2, b2, w2)] {
        base.extend([([a, b, b], w), ([b, a, b], w), ([b, b, a], w)]);
    }
    let m = |x: [f64; 3], y: [f64; 3]| [(x[0] + y[0]) / 2.0, (x[1] + y[1]) / 2.0, (x[2] + y[2]) / 2.0];
    let (v0, v1, v2) = ([1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]);
    let subs = [
        [v0, m(v0, v1), m(v0, v2)],
        [m(v0, v1), v1, m(v1, v2)],
        [m(v0, v2), m(v1, v2), v2],
        [m(v1, v2), m(v0, v2), m(v0, v1)],
    ];
    let mut rule = Vec::with_capacity(28);
    for sub in subs {
        for &(l, w) in &base {
            let b = [0, 1, 2].map(|i| l[0] * sub[0][i] + l[1] * sub[1][i] + l[2] * sub[2][i]);
            rule.push((b, w / 4.0));
        }
    }
    rule
});

/// The kernel around one material point: what its triangles contribute. Computed once per point
/// and step, and read for both F̄ and the cutting load.
#[derive(Debug, Clone, Default)]
pub struct Kernel {
    pub(crate) entries: Vec<KernelEntry>,
}

impl Kernel {
    /// F̄ = I + ∇U averaged over the kernel (dimensionless).
    pub(crate) fn mean_deformation_gradient(&self, tissue: &Tissue, u: &[f64]) -> [[f64; 2]; 2] {
        let mut f = [[1.0, 0.0], [0.0, 1.0]];
        if u.is_empty() {
            return f;
        }
        for e in &self.entries {
            let g = displacement_gradient(tissue.mesh(), e.element, u);
            for r in 0..2 {
                for c in 0..2 {
                    f[r][c] += e.weight * g[r][c];
                }
            }
        }
        f
    }

    /// The direction of F̄τ for material heading `theta`, unwrapped next to `theta`.
    pub(crate) fn world_heading(&self, tissue: &Tissue, u: &[f64], theta: f64) -> f64 {
        let f = self.mean_deformation_gradient(tissue, u);
        let tau = [theta.cos(), theta.sin()];
        let ft = [
            f[0][0] * tau[0] + f[0][1] * tau[1],
            f[1][0] * tau[0] + f[1][1] * tau[1],
        ];
        theta + (tau[0] * ft[1] - tau[1] * ft[0]).atan2(tau[0] * ft[0] + tau[1] * ft[1])
    }

    /// The cutting kernel around `p`: for each triangle it meets, ∫_e k and ∫_e N_i k over the
    /// triangle, normalised by ∫ k (C² bump of radius r_c, integrated with a 28-point rule per
    /// triangle so the kernel's load and averages hardly depend on the mesh).
    fn compute(tissue: &Tissue, p: &MaterialPoint, near: &mut Vec<usize>, out: &mut Vec<KernelEntry>) {
        out.clear();
        let (mesh, rc) = (tissue.mesh(), tissue.kernel_radius());
        mesh.triangles_near(p.pos, rc + tissue.max_circumradius(), near);
        let mut total = 0.0;
        for &t in near.iter() {
            let v = mesh.triangles[t].map(|i| mesh.nodes[i]);
            let mut e = KernelEntry {
                element: t,
                weight: 0.0,
                nodal: [0.0; 3],
            };
            for &(b, w) in KERNEL_RULE.iter() {
                let x = [
                    b[0] * v[0][0] + b[1] * v[1][0] + b[2] * v[2][0],
                    b[0] * v[0][1] + b[1] * v[1][1] + b[2] * v[2][1],
                ];
                let k = w * bump(((x[0] - p.pos[0]).powi(2) + (x[1] - p.pos[1]).powi(2)) / (rc * rc));
                e.weight += k;
                for (n, bi) in e.nodal.iter_mut().zip(b) {
                    *n += k * bi;
                }
            }
            e.weight *= mesh.areas[t];
            e.nodal.iter_mut().for_each(|x| *x *= mesh.areas[t]);
            if e.weight > 0.0 {
                total += e.weight;
                out.push(e);
            }
        }
        if total == 0.0 {
            if p.inside() {
                out.push(KernelEntry {
                    element: p.element as usize,
                    weight: 1.0,
                    nodal: p.weights,
                });
            }
            return;
        }
        for e in out.iter_mut() {
            e.weight /= total;
            e.nodal.iter_mut().for_each(|x| *x /= total);
        }
    }

    /// The kernel around `p` (empty in rigid tissue, where nothing reads it).
    pub(crate) fn around(tissue: &Tissue, p: &MaterialPoint) -> Kernel {
        let mut k = Kernel::default();
        if !tissue.is_rigid() {
            Self::compute(tissue, p, &mut Vec::new(), &mut k.entries);
        }
        k
    }
}
