//! P1 linear elasticity: assembly, Dirichlet elimination and a cached sparse Cholesky
//! factorisation (faer), for any mesh that gives its element stiffness ([`ElasticMesh`]): the
//! plane-strain triangles of `mesh` here, the tetrahedra of `tet` in `fem3`.
//!
//! K(E, ν) = E · K̂(ν), so one numeric factorisation per ν serves every E (model §4): the
//! solution for E is the unit-modulus solution divided by E. The symbolic analysis (AMD ordering,
//! elimination tree) depends only on the mesh and the fixed dofs and is done once.

use crate::error::{check_finite, invalid, CoreError, Result};
use crate::mesh::Mesh;
use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::cholesky::llt::factor::LltRegularization;
use faer::sparse::linalg::cholesky::{factorize_symbolic_cholesky, LltRef, SymbolicCholesky};
use faer::sparse::{SparseColMat, Triplet};
use faer::{Conj, MatMut, Par, Side};
use std::sync::{Arc, Mutex};

/// Element stiffness (6×6, dofs ordered x0 y0 x1 y1 x2 y2) of a P1 triangle in plane strain for
/// unit Young's modulus: K_e = A Bᵀ D B.
pub fn element_stiffness(p: [[f64; 2]; 3], area: f64, nu: f64) -> [[f64; 6]; 6] {
    let s = 1.0 / ((1.0 + nu) * (1.0 - 2.0 * nu));
    let d = [
        [s * (1.0 - nu), s * nu, 0.0],
        [s * nu, s * (1.0 - nu), 0.0],
        [0.0, 0.0, s * (1.0 - 2.0 * nu) / 2.0],
    ];
    let mut bm = [[0.0; 6]; 3];
    for i in 0..3 {
        let (j, k) = ((i + 1) % 3, (i + 2) % 3);
        let b = (p[j][1] - p[k][1]) / (2.0 * area);
        let c = (p[k][0] - p[j][0]) / (2.0 * area);
        bm[0][2 * i] = b;
        bm[1][2 * i + 1] = c;
        bm[2][2 * i] = c;
        bm[2][2 * i + 1] = b;
    }
    bt_d_b(&bm, &d, area)
}

/// `measure` · Bᵀ D B for a strain–displacement matrix B (S strains × C dofs) and a constitutive
/// matrix D (S × S): the stiffness of an element on which B is constant.
pub(crate) fn bt_d_b<const S: usize, const C: usize>(
    b: &[[f64; C]; S],
    d: &[[f64; S]; S],
    measure: f64,
) -> [[f64; C]; C] {
    let mut db = [[0.0; C]; S];
    for r in 0..S {
        for c in 0..C {
            db[r][c] = (0..S).map(|k| d[r][k] * b[k][c]).sum();
        }
    }
    let mut ke = [[0.0; C]; C];
    for r in 0..C {
        for c in 0..C {
            ke[r][c] = measure * (0..S).map(|k| b[k][r] * db[k][c]).sum::<f64>();
        }
    }
    ke
}

/// Displacement gradient ∇U (constant on a P1 triangle), `u` the 2n nodal displacements.
pub fn displacement_gradient(mesh: &Mesh, t: usize, u: &[f64]) -> [[f64; 2]; 2] {
    let tri = mesh.triangles[t];
    let p = tri.map(|v| mesh.nodes[v]);
    let area = mesh.areas[t];
    let mut g = [[0.0; 2]; 2];
    for i in 0..3 {
        let (j, k) = ((i + 1) % 3, (i + 2) % 3);
        let dx = (p[j][1] - p[k][1]) / (2.0 * area);
        let dy = (p[k][0] - p[j][0]) / (2.0 * area);
        for c in 0..2 {
            let ui = u[2 * tri[i] + c];
            g[c][0] += ui * dx;
            g[c][1] += ui * dy;
        }
    }
    g
}

/// What the elasticity operator needs of a mesh: `DIM` displacement components per node (dofs
/// ordered node-major, x0 y0 [z0] x1 …), elements of `ELEMENT_NODES` nodes and each element's
/// stiffness for unit Young's modulus.
pub trait ElasticMesh: std::fmt::Debug + Send + Sync {
    /// Displacement components per node.
    const DIM: usize;
    /// Nodes per element.
    const ELEMENT_NODES: usize;
    fn node_count(&self) -> usize;
    fn element_count(&self) -> usize;
    /// The nodes of element `e`.
    fn element_nodes(&self, e: usize) -> &[usize];
    /// K̂_e(ν), row-major into `ke` ((DIM · ELEMENT_NODES)² values), rows and columns ordered
    /// node-major like the global dofs.
    fn element_stiffness_into(&self, e: usize, nu: f64, ke: &mut [f64]);
}

impl ElasticMesh for Mesh {
    const DIM: usize = 2;
    const ELEMENT_NODES: usize = 3;

    fn node_count(&self) -> usize {
        self.nodes.len()
    }

    fn element_count(&self) -> usize {
        self.triangles.len()
    }

    fn element_nodes(&self, e: usize) -> &[usize] {
        &self.triangles[e]
    }

    fn element_stiffness_into(&self, e: usize, nu: f64, ke: &mut [f64]) {
        let k = element_stiffness(self.triangles[e].map(|v| self.nodes[v]), self.areas[e], nu);
        ke.copy_from_slice(k.as_flattened());
    }
}

/// A numeric sparse LLᵀ factor of K̂(ν) restricted to the free dofs.
#[derive(Debug)]
struct Factor {
    values: Vec<f64>,
}

/// The elasticity operator of one mesh with fixed (Dirichlet) dofs.
#[derive(Debug)]
pub struct Elasticity<M: ElasticMesh = Mesh> {
    mesh: Arc<M>,
    /// Global dof → index among the free dofs, `usize::MAX` for fixed ones.
    free_index: Vec<usize>,
    n_free: usize,
    symbolic: SymbolicCholesky<usize>,
    /// Numeric factors keyed by the bits of ν; small, since ν changes only in finite differences.
    factors: Mutex<Vec<(u64, Arc<Factor>)>>,
}

const MAX_CACHED_FACTORS: usize = 8;

impl<M: ElasticMesh> Elasticity<M> {
    /// Sets up the operator. `fixed_nodes` are held at zero displacement (every component).
    pub fn new(mesh: Arc<M>, fixed_nodes: &[usize]) -> Result<Self> {
        let n = mesh.node_count();
        if let Some(&i) = fixed_nodes.iter().find(|&&i| i >= n) {
            return Err(invalid(
                "fixed_nodes",
                format!("node {i} does not exist ({n} nodes)"),
            ));
        }
        if fixed_nodes.is_empty() {
            return Err(invalid(
                "fixed_nodes",
                "no node is fixed: the stiffness matrix is singular",
            ));
        }
        let mut held = vec![false; n];
        fixed_nodes.iter().for_each(|&i| held[i] = true);
        if held.iter().all(|&h| h) {
            return Err(invalid("fixed_nodes", "every node is fixed"));
        }
        let dofs: Vec<usize> = fixed_nodes
            .iter()
            .flat_map(|&i| (0..M::DIM).map(move |c| M::DIM * i + c))
            .collect();
        Self::with_fixed_dofs(mesh, &dofs)
    }

    /// Sets up the operator with the global dofs `fixed_dofs` (node · DIM + component) held: a
    /// node may be held in some components only (a roller).
    pub fn with_fixed_dofs(mesh: Arc<M>, fixed_dofs: &[usize]) -> Result<Self> {
        let ndof = M::DIM * mesh.node_count();
        let mut fixed = vec![false; ndof];
        for &g in fixed_dofs {
            if g >= ndof {
                return Err(invalid(
                    "fixed_dofs",
                    format!("dof {g} does not exist ({ndof} dofs)"),
                ));
            }
            fixed[g] = true;
        }
        if !fixed.iter().any(|&f| f) {
            return Err(invalid(
                "fixed_dofs",
                "no dof is fixed: the stiffness matrix is singular",
            ));
        }
        let mut free_index = vec![usize::MAX; ndof];
        let mut n_free = 0;
        for (g, &f) in fixed.iter().enumerate() {
            if !f {
                free_index[g] = n_free;
                n_free += 1;
            }
        }
        if n_free == 0 {
            return Err(invalid("fixed_dofs", "every dof is fixed"));
        }
        let k = assemble(&*mesh, &free_index, n_free, 0.3)?;
        let symbolic =
            factorize_symbolic_cholesky(k.symbolic(), Side::Lower, Default::default(), Default::default())
                .map_err(|e| CoreError::Numerical(format!("symbolic Cholesky failed: {e:?}")))?;
        Ok(Self {
            mesh,
            free_index,
            n_free,
            symbolic,
            factors: Mutex::new(Vec::new()),
        })
    }

    pub fn mesh(&self) -> &Arc<M> {
        &self.mesh
    }

    pub fn n_free(&self) -> usize {
        self.n_free
    }

    /// Global dof → free index (`usize::MAX` for fixed dofs).
    pub fn free_index(&self) -> &[usize] {
        &self.free_index
    }

    fn factor(&self, nu: f64) -> Result<Arc<Factor>> {
        if !(nu > -1.0 && nu < 0.5) {
            return Err(invalid(
                "poisson_ratio",
                format!("must be in (-1, 0.5), got {nu}"),
            ));
        }
        let key = nu.to_bits();
        if let Some((_, f)) = self.factors.lock().unwrap().iter().find(|(k, _)| *k == key) {
            return Ok(f.clone());
        }
        let k = assemble(&*self.mesh, &self.free_index, self.n_free, nu)?;
        let mut values = vec![0.0; self.symbolic.len_val()];
        let mut buf = MemBuffer::new(
            self.symbolic
                .factorize_numeric_llt_scratch::<f64>(Par::Seq, Default::default()),
        );
        self.symbolic
            .factorize_numeric_llt::<f64>(
                &mut values,
                k.as_ref(),
                Side::Lower,
                LltRegularization::default(),
                Par::Seq,
                MemStack::new(&mut buf),
                Default::default(),
            )
            .map_err(|e| CoreError::Numerical(format!("stiffness matrix is not positive definite: {e:?}")))?;
        let f = Arc::new(Factor { values });
        let mut cache = self.factors.lock().unwrap();
        if cache.len() >= MAX_CACHED_FACTORS {
            cache.remove(0);
        }
        cache.push((key, f.clone()));
        Ok(f)
    }

    /// Solves K̂(ν) x = rhs in place over the free dofs (length `n_free`). Sequential: callers
    /// parallelise over runs, not inside one solve.
    pub fn solve_free_in_place(&self, nu: f64, rhs: &mut [f64]) -> Result<()> {
        assert_eq!(rhs.len(), self.n_free);
        let f = self.factor(nu)?;
        let llt = LltRef::<usize, f64>::new(&self.symbolic, &f.values);
        let mut buf = MemBuffer::new(self.symbolic.solve_in_place_scratch::<f64>(1, Par::Seq));
        let n = rhs.len();
        llt.solve_in_place_with_conj(
            Conj::No,
            MatMut::from_column_major_slice_mut(rhs, n, 1),
            Par::Seq,
            MemStack::new(&mut buf),
        );
        Ok(())
    }

    /// u + K̂(ν)⁻¹ rhs: the field `u` (2n) with the solution of the free-dof load `rhs` added.
    pub fn add_solution(&self, nu: f64, mut rhs: Vec<f64>, u: &[f64]) -> Result<Vec<f64>> {
        self.solve_free_in_place(nu, &mut rhs)?;
        let mut new_u = u.to_vec();
        for (g, &i) in self.free_index.iter().enumerate() {
            if i != usize::MAX {
                new_u[g] += rhs[i];
            }
        }
        Ok(new_u)
    }

    /// Solves K̂(ν) X = B in place for `k` right-hand sides stored column-major in `cols`
    /// (n_free × k). Sequential, like [`solve_free_in_place`](Self::solve_free_in_place).
    pub fn solve_free_columns_in_place(&self, nu: f64, cols: &mut [f64], k: usize) -> Result<()> {
        assert_eq!(cols.len(), self.n_free * k);
        let f = self.factor(nu)?;
        let llt = LltRef::<usize, f64>::new(&self.symbolic, &f.values);
        let mut buf = MemBuffer::new(self.symbolic.solve_in_place_scratch::<f64>(k, Par::Seq));
        llt.solve_in_place_with_conj(
            Conj::No,
            MatMut::from_column_major_slice_mut(cols, self.n_free, k),
            Par::Seq,
            MemStack::new(&mut buf),
        );
        Ok(())
    }

    /// Displacements (DIM · n) for nodal forces (DIM · n; N, or N per mm of thickness in plane
    /// strain) with Young's modulus `e` (MPa), fixed dofs at zero.
    pub fn solve(&self, e: f64, nu: f64, forces: &[f64]) -> Result<Vec<f64>> {
        self.solve_with_prescribed(e, nu, forces, None)
    }

    /// Like [`solve`](Self::solve), with the fixed dofs held at `prescribed` (DIM · n, only fixed
    /// entries read): the known columns move to the right-hand side.
    pub fn solve_with_prescribed(
        &self,
        e: f64,
        nu: f64,
        forces: &[f64],
        prescribed: Option<&[f64]>,
    ) -> Result<Vec<f64>> {
        if !(e.is_finite() && e > 0.0) {
            return Err(invalid("youngs_modulus", format!("must be positive, got {e}")));
        }
        let ndof = M::DIM * self.mesh.node_count();
        if forces.len() != ndof {
            return Err(invalid(
                "nodal_forces",
                format!("expected {ndof} values, got {}", forces.len()),
            ));
        }
        check_finite("nodal_forces", forces)?;
        if let Some(u0) = prescribed {
            if u0.len() != ndof {
                return Err(invalid(
                    "fixed_values",
                    format!("expected {ndof} values, got {}", u0.len()),
                ));
            }
            check_finite("fixed_values", u0)?;
        }
        let mut rhs = vec![0.0; self.n_free];
        for (g, &fi) in self.free_index.iter().enumerate() {
            if fi != usize::MAX {
                rhs[fi] = forces[g] / e;
                if !rhs[fi].is_finite() {
                    return Err(invalid(
                        "youngs_modulus",
                        format!("{e:e} is so small that nodal_forces / E overflows"),
                    ));
                }
            }
        }
        if let Some(u0) = prescribed {
            let size = M::DIM * M::ELEMENT_NODES;
            let mut ke = vec![0.0; size * size];
            for t in 0..self.mesh.element_count() {
                let nodes = self.mesh.element_nodes(t);
                self.mesh.element_stiffness_into(t, nu, &mut ke);
                for a in 0..size {
                    let fa = self.free_index[M::DIM * nodes[a / M::DIM] + a % M::DIM];
                    if fa == usize::MAX {
                        continue;
                    }
                    for b in 0..size {
                        let gb = M::DIM * nodes[b / M::DIM] + b % M::DIM;
                        if self.free_index[gb] == usize::MAX {
                            rhs[fa] -= ke[a * size + b] * u0[gb];
                        }
                    }
                }
            }
        }
        self.solve_free_in_place(nu, &mut rhs)?;
        let mut u = vec![0.0; ndof];
        for (g, &fi) in self.free_index.iter().enumerate() {
            u[g] = if fi != usize::MAX {
                rhs[fi]
            } else {
                prescribed.map_or(0.0, |p| p[g])
            };
        }
        if let Some(i) = u.iter().position(|x| !x.is_finite()) {
            let what = if prescribed.is_some() {
                "nodal_forces or fixed_values"
            } else {
                "nodal_forces"
            };
            return Err(invalid(
                "nodal_forces",
                format!(
                    "{what} too large for this mesh and E: the displacement of node {} overflows",
                    i / M::DIM
                ),
            ));
        }
        Ok(u)
    }
}

/// Lower triangle of K̂(ν) over the free dofs.
fn assemble<M: ElasticMesh>(
    mesh: &M,
    free_index: &[usize],
    n_free: usize,
    nu: f64,
) -> Result<SparseColMat<usize, f64>> {
    let size = M::DIM * M::ELEMENT_NODES;
    let mut triplets = Vec::with_capacity(mesh.element_count() * size * (size + 1) / 2);
    let mut ke = vec![0.0; size * size];
    for t in 0..mesh.element_count() {
        let nodes = mesh.element_nodes(t);
        mesh.element_stiffness_into(t, nu, &mut ke);
        for a in 0..size {
            let ia = free_index[M::DIM * nodes[a / M::DIM] + a % M::DIM];
            if ia == usize::MAX {
                continue;
            }
            for b in 0..size {
                let ib = free_index[M::DIM * nodes[b / M::DIM] + b % M::DIM];
                if ib != usize::MAX && ia >= ib {
                    triplets.push(Triplet::new(ia, ib, ke[a * size + b]));
                }
            }
        }
    }
    SparseColMat::try_new_from_triplets(n_free, n_free, &triplets)
        .map_err(|e| CoreError::Numerical(format!("sparse assembly failed: {e:?}")))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn element_stiffness_is_symmetric_with_rigid_modes_in_its_kernel() {
        let p = [[0.0, 0.0], [2.0, 0.3], [0.5, 1.7]];
        let area =
            0.5 * ((p[1][0] - p[0][0]) * (p[2][1] - p[0][1]) - (p[2][0] - p[0][0]) * (p[1][1] - p[0][1]));
        let ke = element_stiffness(p, area, 0.3);
        let modes: [[f64; 6]; 3] = [
            [1.0, 0.0, 1.0, 0.0, 1.0, 0.0],
            [0.0, 1.0, 0.0, 1.0, 0.0, 1.0],
            [-p[0][1], p[0][0], -p[1][1], p[1][0], -p[2][1], p[2][0]],
        ];
        for (r, row) in ke.iter().enumerate() {
            for (c, &k) in row.iter().enumerate() {
                assert!((k - ke[c][r]).abs() < 1e-12);
            }
            for m in &modes {
                let v: f64 = row.iter().zip(m).map(|(k, m)| k * m).sum();
                assert!(v.abs() < 1e-12);
            }
        }
    }

    #[test]
    fn uniaxial_tension_matches_plane_strain_hookes_law() {
        // Bar [0,4]×[0,1]; left edge fixed; traction σ on the right edge.  With the left edge
        // clamped the field is not exactly uniaxial near it, so compare the far-end stretch of a
        // roller-free solution through the prescribed-displacement path instead: impose the exact
        // uniaxial plane-strain field on the whole boundary and check the interior.
        let mesh =
            Arc::new(Mesh::from_polygon(&[[0.0, 0.0], [4.0, 0.0], [4.0, 1.0], [0.0, 1.0]], 0.3).unwrap());
        let (e, nu, sigma) = (2.0, 0.3, 0.1);
        // Plane strain, σ_yy = 0, σ_xx = σ: ε_xx = (1-ν²)σ/E, ε_yy = -ν(1+ν)σ/E.
        let exx = (1.0 - nu * nu) * sigma / e;
        let eyy = -nu * (1.0 + nu) * sigma / e;
        let boundary: Vec<usize> = (0..mesh.nodes.len())
            .filter(|&i| {
                let p = mesh.nodes[i];
                p[0].abs() < 1e-9
                    || (p[0] - 4.0).abs() < 1e-9
                    || p[1].abs() < 1e-9
                    || (p[1] - 1.0).abs() < 1e-9
            })
            .collect();
        let op = Elasticity::new(mesh.clone(), &boundary).unwrap();
        let exact: Vec<f64> = mesh.nodes.iter().flat_map(|p| [exx * p[0], eyy * p[1]]).collect();
        let u = op
            .solve_with_prescribed(e, nu, &vec![0.0; exact.len()], Some(&exact))
            .unwrap();
        for (a, b) in u.iter().zip(&exact) {
            assert!((a - b).abs() < 1e-12, "{a} vs {b}");
        }
    }

    #[test]
    fn solution_scales_as_one_over_e_and_factor_is_cached() {
        let mesh =
            Arc::new(Mesh::from_polygon(&[[0.0, 0.0], [3.0, 0.0], [3.0, 2.0], [0.0, 2.0]], 0.4).unwrap());
        let fixed = mesh.nodes_on_segment([3.0, 0.0], [3.0, 2.0], 1e-9);
        let op = Elasticity::new(mesh.clone(), &fixed).unwrap();
        let mut f = vec![0.0; 2 * mesh.nodes.len()];
        f[0] = 0.01;
        f[3] = -0.02;
        let u1 = op.solve(1.0, 0.45, &f).unwrap();
        let u4 = op.solve(4.0, 0.45, &f).unwrap();
        for (a, b) in u1.iter().zip(&u4) {
            assert!((a - 4.0 * b).abs() <= 1e-14 * a.abs().max(1e-30) * 10.0);
        }
        assert_eq!(op.factors.lock().unwrap().len(), 1);
        assert!(op.solve(1.0, 0.5, &f).is_err());
        assert!(op.solve(0.0, 0.3, &f).is_err());
    }
}
