//! P1 tetrahedra in isotropic linear elasticity (model §13): the 6×6 constitutive matrix, the
//! 12×12 element stiffness and the [`ElasticMesh`] a [`TetMesh`] is to `fem`'s operator, so the
//! 3-D tissue is assembled, factorised once per ν and solved by the same [`Elasticity`] code as
//! the plane-strain one (E rescales: K(E, ν) = E · K̂(ν)).
//!
//! [`Elasticity`]: crate::fem::Elasticity

use crate::fem::{bt_d_b, ElasticMesh};
use crate::tet::TetMesh;

/// D(E = 1, ν) in Voigt order (xx, yy, zz, yz, xz, xy) with engineering shear strains γ = 2ε:
/// σ = D ε, λ = ν / ((1 + ν)(1 − 2ν)), μ = 1 / (2(1 + ν)) (Hooke's law; D(E, ν) = E · D(1, ν)).
pub fn isotropic_d(nu: f64) -> [[f64; 6]; 6] {
    let lambda = nu / ((1.0 + nu) * (1.0 - 2.0 * nu));
    let mu = 1.0 / (2.0 * (1.0 + nu));
    let (a, l, m) = (lambda + 2.0 * mu, lambda, mu);
    [
        [a, l, l, 0.0, 0.0, 0.0],
        [l, a, l, 0.0, 0.0, 0.0],
        [l, l, a, 0.0, 0.0, 0.0],
        [0.0, 0.0, 0.0, m, 0.0, 0.0],
        [0.0, 0.0, 0.0, 0.0, m, 0.0],
        [0.0, 0.0, 0.0, 0.0, 0.0, m],
    ]
}

/// The 6×12 strain–displacement matrix B of a P1 tetrahedron from its shape-function gradients
/// `g` (dofs x0 y0 z0 x1 …): ε = B u.
fn strain_displacement(g: &[[f64; 3]; 4]) -> [[f64; 12]; 6] {
    let mut b = [[0.0; 12]; 6];
    for (i, gi) in g.iter().enumerate() {
        let (x, y, z) = (3 * i, 3 * i + 1, 3 * i + 2);
        b[0][x] = gi[0];
        b[1][y] = gi[1];
        b[2][z] = gi[2];
        // γ_yz = ∂u_y/∂z + ∂u_z/∂y, γ_xz = ∂u_x/∂z + ∂u_z/∂x, γ_xy = ∂u_x/∂y + ∂u_y/∂x.
        b[3][y] = gi[2];
        b[3][z] = gi[1];
        b[4][x] = gi[2];
        b[4][z] = gi[0];
        b[5][x] = gi[1];
        b[5][y] = gi[0];
    }
    b
}

/// Element stiffness (12×12, dofs x0 y0 z0 x1 … z3) of a P1 tetrahedron for unit Young's
/// modulus: K_e = V Bᵀ D B, `g` its shape-function gradients and `volume` its volume (mm³).
pub fn element_stiffness(g: &[[f64; 3]; 4], volume: f64, nu: f64) -> [[f64; 12]; 12] {
    bt_d_b(&strain_displacement(g), &isotropic_d(nu), volume)
}

impl ElasticMesh for TetMesh {
    const DIM: usize = 3;
    const ELEMENT_NODES: usize = 4;

    fn node_count(&self) -> usize {
        self.nodes.len()
    }

    fn element_count(&self) -> usize {
        self.tetrahedra.len()
    }

    fn element_nodes(&self, e: usize) -> &[usize] {
        &self.tetrahedra[e]
    }

    fn element_stiffness_into(&self, e: usize, nu: f64, ke: &mut [f64]) {
        let k = element_stiffness(&self.shape_gradients(e), self.volumes[e], nu);
        ke.copy_from_slice(k.as_flattened());
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fem::Elasticity;
    use std::sync::Arc;

    fn tet() -> TetMesh {
        let nodes = vec![
            [0.1, 0.2, -0.3],
            [2.0, 0.1, 0.0],
            [0.3, 1.7, 0.2],
            [0.2, 0.4, 1.9],
        ];
        TetMesh::new(nodes, vec![[0, 1, 2, 3]]).unwrap()
    }

    #[test]
    fn element_stiffness_is_symmetric_with_the_six_rigid_modes_in_its_kernel() {
        let m = tet();
        let ke = element_stiffness(&m.shape_gradients(0), m.volumes[0], 0.3);
        let mut modes = vec![];
        for c in 0..3 {
            modes.push(
                (0..12)
                    .map(|i| if i % 3 == c { 1.0 } else { 0.0 })
                    .collect::<Vec<_>>(),
            );
        }
        for (a, b) in [(0, 1), (1, 2), (2, 0)] {
            // The infinitesimal rotation about the third axis: u_a = −x_b, u_b = x_a.
            let mut r = vec![0.0; 12];
            for (i, p) in m.nodes.iter().enumerate() {
                r[3 * i + a] = -p[b];
                r[3 * i + b] = p[a];
            }
            modes.push(r);
        }
        for (r, row) in ke.iter().enumerate() {
            for (c, &k) in row.iter().enumerate() {
                assert!((k - ke[c][r]).abs() < 1e-12);
            }
            for mode in &modes {
                let v: f64 = row.iter().zip(mode).map(|(k, m)| k * m).sum();
                assert!(v.abs() < 1e-12, "{v}");
            }
        }
    }

    /// The unit cube as 12 tetrahedra: each face split into two triangles coned to an off-centre
    /// interior node (node 8). Corner i is (i & 1, i >> 1 & 1, i >> 2 & 1).
    fn cube() -> TetMesh {
        let mut nodes: Vec<[f64; 3]> = (0..8)
            .map(|i| [(i & 1) as f64, ((i >> 1) & 1) as f64, ((i >> 2) & 1) as f64])
            .collect();
        nodes.push([0.45, 0.55, 0.5]);
        let tets: Vec<[usize; 4]> = CUBE_FACES
            .iter()
            .flat_map(|f| [[f[0], f[1], f[2], 8], [f[0], f[2], f[3], 8]])
            .collect();
        TetMesh::new(nodes, tets).unwrap()
    }

    /// The cube's faces as corner loops; the last one is the face x = 1.
    const CUBE_FACES: [[usize; 4]; 6] = [
        [0, 1, 3, 2],
        [4, 5, 7, 6],
        [0, 1, 5, 4],
        [2, 3, 7, 6],
        [0, 2, 6, 4],
        [1, 3, 7, 5],
    ];

    #[test]
    fn a_linear_field_imposed_on_every_node_but_one_is_reproduced_there() {
        // Patch test: every corner held at u = A x, the interior node free, no load.
        let mesh = Arc::new(cube());
        let a = [[0.01, -0.02, 0.005], [0.003, 0.02, -0.01], [-0.007, 0.004, 0.015]];
        let exact: Vec<f64> = mesh
            .nodes
            .iter()
            .flat_map(|p| (0..3).map(move |r| (0..3).map(|c| a[r][c] * p[c]).sum::<f64>()))
            .collect();
        let op = Elasticity::new(mesh, &(0..8).collect::<Vec<_>>()).unwrap();
        let u = op
            .solve_with_prescribed(3.0, 0.4, &vec![0.0; exact.len()], Some(&exact))
            .unwrap();
        for (x, y) in u.iter().zip(&exact) {
            assert!((x - y).abs() < 1e-14, "{x} vs {y}");
        }
    }

    #[test]
    fn a_cube_on_rollers_under_uniaxial_traction_follows_hookes_law() {
        // Rollers on x = 0, y = 0, z = 0 (one component each), traction σ on x = 1 as consistent
        // nodal forces (σ A / 3 per corner of each face triangle): u = (σ/E x, −ν σ/E y, −ν σ/E z).
        let mesh = Arc::new(cube());
        let (e, nu, sigma) = (2.0, 0.3, 0.1);
        let mut fixed = vec![];
        for (i, p) in mesh.nodes.iter().enumerate() {
            for (c, &x) in p.iter().enumerate() {
                if x == 0.0 {
                    fixed.push(3 * i + c);
                }
            }
        }
        let mut f = vec![0.0; 3 * mesh.nodes.len()];
        let end = CUBE_FACES[5];
        for tri in [[end[0], end[1], end[2]], [end[0], end[2], end[3]]] {
            for v in tri {
                f[3 * v] += sigma * 0.5 / 3.0;
            }
        }
        let op = Elasticity::with_fixed_dofs(mesh.clone(), &fixed).unwrap();
        let u = op.solve(e, nu, &f).unwrap();
        let strain = sigma / e;
        for (i, p) in mesh.nodes.iter().enumerate() {
            let exact = [strain * p[0], -nu * strain * p[1], -nu * strain * p[2]];
            let got = &u[3 * i..3 * i + 3];
            for (a, b) in got.iter().zip(exact) {
                assert!((a - b).abs() < 1e-14, "node {i}: {got:?} vs {exact:?}");
            }
        }
    }
}
