//! The 3-D tissue (model §14): a tetrahedral mesh, its elasticity (none when rigid), where a
//! material point lies in it and what is read of a displacement field U there. The 3-D
//! counterpart of `tissue`; it knows nothing of the needle.

use crate::error::{invalid, Result};
use crate::fem::Elasticity;
use crate::tet::{distance, TetMesh, Vec3};
use parry3d_f64::math::Vector;
use parry3d_f64::query::PointQueryWithLocation;
use parry3d_f64::shape::TriMesh;
use std::collections::HashMap;
use std::sync::Arc;

/// A point of the 3-D tissue in material coordinates with its tetrahedron and barycentric weights,
/// so φ(P) = P + U(P) is one interpolation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MaterialPoint3 {
    pub pos: Vec3,
    /// Containing tetrahedron, `u32::MAX` outside the tissue.
    pub element: u32,
    pub weights: [f64; 4],
}

impl MaterialPoint3 {
    pub fn inside(&self) -> bool {
        self.element != u32::MAX
    }
}

/// A point counts as inside a tetrahedron when no barycentric weight is below this: points on a
/// shared face belong to the first tetrahedron that holds them.
const INSIDE_TOLERANCE: f64 = 1e-12;

/// Uniform buckets of tetrahedra by bounding box, for point location and neighbourhoods.
#[derive(Debug)]
struct Buckets {
    lo: Vec3,
    cell: f64,
    dims: [usize; 3],
    /// CSR: tetrahedra of cell c are items[start[c]..start[c + 1]], ascending.
    start: Vec<u32>,
    items: Vec<u32>,
}

/// Most cells of the buckets: about one per tetrahedron is enough, and a mesh of a few long
/// slivers must not allocate a huge grid.
const MAX_CELLS_PER_TET: usize = 4;

impl Buckets {
    fn new(mesh: &TetMesh) -> Self {
        let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
        for p in &mesh.nodes {
            for k in 0..3 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        let n = mesh.tetrahedra.len();
        let mean_volume = mesh.volumes.iter().sum::<f64>() / n as f64;
        // About one tetrahedron's edge per cell, at least so many that the grid stays small.
        let extent = (0..3)
            .map(|k| hi[k] - lo[k])
            .fold(0.0, f64::max)
            .max(f64::MIN_POSITIVE);
        let mut cell = (6.0 * mean_volume).cbrt().max(extent * 1e-6);
        let cells = |c: f64| {
            (0..3)
                .map(|k| ((hi[k] - lo[k]) / c).floor() as usize + 1)
                .product::<usize>()
        };
        while cells(cell) > MAX_CELLS_PER_TET * n + 64 {
            cell *= 1.5;
        }
        let dims = [0, 1, 2].map(|k| ((hi[k] - lo[k]) / cell).floor() as usize + 1);
        let index =
            |p: Vec3| [0, 1, 2].map(|k| (((p[k] - lo[k]) / cell).floor().max(0.0) as usize).min(dims[k] - 1));
        let mut per_cell: Vec<Vec<u32>> = vec![Vec::new(); dims[0] * dims[1] * dims[2]];
        for (t, tet) in mesh.tetrahedra.iter().enumerate() {
            let (mut a, mut b) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
            for &v in tet {
                for k in 0..3 {
                    a[k] = a[k].min(mesh.nodes[v][k]);
                    b[k] = b[k].max(mesh.nodes[v][k]);
                }
            }
            let (i0, i1) = (index(a), index(b));
            for i in i0[0]..=i1[0] {
                for j in i0[1]..=i1[1] {
                    for k in i0[2]..=i1[2] {
                        per_cell[(i * dims[1] + j) * dims[2] + k].push(t as u32);
                    }
                }
            }
        }
        let mut start = Vec::with_capacity(per_cell.len() + 1);
        let mut items = Vec::new();
        start.push(0);
        for c in per_cell {
            items.extend(c);
            start.push(items.len() as u32);
        }
        Self {
            lo,
            cell,
            dims,
            start,
            items,
        }
    }

    fn cell_range(&self, a: Vec3, b: Vec3) -> Option<[[usize; 2]; 3]> {
        let mut r = [[0; 2]; 3];
        for k in 0..3 {
            let (x0, x1) = ((a[k] - self.lo[k]) / self.cell, (b[k] - self.lo[k]) / self.cell);
            if !(x1 >= 0.0 && x0 < self.dims[k] as f64) {
                return None;
            }
            r[k] = [
                x0.floor().max(0.0) as usize,
                (x1.floor() as usize).min(self.dims[k] - 1),
            ];
        }
        Some(r)
    }

    /// The tetrahedra whose boxes meet the box [a, b], ascending, each once.
    fn in_box(&self, a: Vec3, b: Vec3, out: &mut Vec<usize>) {
        out.clear();
        let Some(r) = self.cell_range(a, b) else { return };
        for i in r[0][0]..=r[0][1] {
            for j in r[1][0]..=r[1][1] {
                for k in r[2][0]..=r[2][1] {
                    let c = (i * self.dims[1] + j) * self.dims[2] + k;
                    out.extend(
                        self.items[self.start[c] as usize..self.start[c + 1] as usize]
                            .iter()
                            .map(|&t| t as usize),
                    );
                }
            }
        }
        out.sort_unstable();
        out.dedup();
    }
}

/// The mesh's boundary faces as a surface (for the nearest boundary point) and each face's
/// tetrahedron.
#[derive(Debug)]
struct Boundary {
    surface: TriMesh,
    tet_of_face: Vec<u32>,
}

impl Boundary {
    fn new(mesh: &TetMesh) -> Result<Self> {
        let mut count: HashMap<[usize; 3], (u32, u32)> = HashMap::with_capacity(2 * mesh.tetrahedra.len());
        for (t, tet) in mesh.tetrahedra.iter().enumerate() {
            for skip in 0..4 {
                let mut f = [0; 3];
                let mut j = 0;
                for (i, &v) in tet.iter().enumerate() {
                    if i != skip {
                        f[j] = v;
                        j += 1;
                    }
                }
                f.sort_unstable();
                count.entry(f).or_insert((0, t as u32)).0 += 1;
            }
        }
        let mut faces: Vec<([usize; 3], u32)> = count
            .into_iter()
            .filter(|(_, (n, _))| *n == 1)
            .map(|(f, (_, t))| (f, t))
            .collect();
        // A HashMap's order is not reproducible: sort so the surface is the same in every run.
        faces.sort_unstable();
        if faces.is_empty() {
            return Err(invalid("tetrahedra", "the mesh has no boundary"));
        }
        let vertices = mesh.nodes.iter().map(|p| Vector::new(p[0], p[1], p[2])).collect();
        let indices = faces.iter().map(|(f, _)| f.map(|v| v as u32)).collect();
        let surface = TriMesh::new(vertices, indices)
            .map_err(|e| invalid("tetrahedra", format!("the boundary is not a triangle mesh: {e}")))?;
        Ok(Self {
            surface,
            tet_of_face: faces.iter().map(|(_, t)| *t).collect(),
        })
    }
}

/// A P1 tetrahedral tissue (material frame, mm) with its held dofs and, unless rigid, its
/// elasticity. U has 3 dofs per node (x0, y0, z0, x1, …), mm.
#[derive(Debug)]
pub struct Tissue3 {
    mesh: Arc<TetMesh>,
    /// Shape-function gradients of each tetrahedron.
    grads: Vec<[Vec3; 4]>,
    buckets: Buckets,
    boundary: Boundary,
    /// `None` in rigid mode.
    elasticity: Option<Elasticity<TetMesh>>,
    fixed_dofs: Vec<usize>,
    kernel_radius: f64,
    quad_spacing: f64,
    /// Largest centroid-to-vertex distance: how far a tetrahedron reaches beyond its centroid, mm.
    max_circumradius: f64,
}

impl Tissue3 {
    /// The tissue of `mesh` held at `fixed_dofs` (node · 3 + component), with a kernel of radius
    /// `kernel_radius` (mm); sets up the stiffness (not yet factorised) unless `rigid`.
    pub fn new(mesh: Arc<TetMesh>, fixed_dofs: Vec<usize>, rigid: bool, kernel_radius: f64) -> Result<Self> {
        let elasticity = if rigid {
            None
        } else {
            Some(Elasticity::with_fixed_dofs(mesh.clone(), &fixed_dofs)?)
        };
        let grads = (0..mesh.tetrahedra.len())
            .map(|t| mesh.shape_gradients(t))
            .collect();
        let mut edges = 0.0;
        for tet in &mesh.tetrahedra {
            for i in 0..4 {
                for j in i + 1..4 {
                    let (a, b) = (mesh.nodes[tet[i]], mesh.nodes[tet[j]]);
                    edges += distance(a, b);
                }
            }
        }
        let quad_spacing = 0.5 * edges / (6.0 * mesh.tetrahedra.len() as f64);
        let max_circumradius = mesh
            .tetrahedra
            .iter()
            .flat_map(|tet| {
                let c: Vec3 =
                    std::array::from_fn(|k| tet.iter().map(|&v| mesh.nodes[v][k]).sum::<f64>() / 4.0);
                tet.map(|v| distance(mesh.nodes[v], c))
            })
            .fold(0.0, f64::max);
        Ok(Self {
            buckets: Buckets::new(&mesh),
            boundary: Boundary::new(&mesh)?,
            mesh,
            grads,
            elasticity,
            fixed_dofs,
            kernel_radius,
            quad_spacing,
            max_circumradius,
        })
    }

    pub fn mesh(&self) -> &Arc<TetMesh> {
        &self.mesh
    }

    pub fn elasticity(&self) -> Option<&Elasticity<TetMesh>> {
        self.elasticity.as_ref()
    }

    pub fn fixed_dofs(&self) -> &[usize] {
        &self.fixed_dofs
    }

    pub fn is_rigid(&self) -> bool {
        self.elasticity.is_none()
    }

    /// Length of U: 3 per node, 0 in rigid mode (U ≡ 0).
    pub fn n_dofs(&self) -> usize {
        if self.is_rigid() {
            0
        } else {
            3 * self.mesh.nodes.len()
        }
    }

    pub fn kernel_radius(&self) -> f64 {
        self.kernel_radius
    }

    pub fn quad_spacing(&self) -> f64 {
        self.quad_spacing
    }

    pub fn max_circumradius(&self) -> f64 {
        self.max_circumradius
    }

    /// Barycentric weights of `p` in tetrahedron `t`.
    pub fn barycentric(&self, t: usize, p: Vec3) -> [f64; 4] {
        let p0 = self.mesh.nodes[self.mesh.tetrahedra[t][0]];
        let d = [p[0] - p0[0], p[1] - p0[1], p[2] - p0[2]];
        let g = &self.grads[t];
        let mut w = [0.0; 4];
        for i in 1..4 {
            w[i] = g[i][0] * d[0] + g[i][1] * d[1] + g[i][2] * d[2];
        }
        w[0] = 1.0 - w[1] - w[2] - w[3];
        w
    }

    /// Locates a material point (outside the tissue: no element).
    pub fn material_point(&self, p: Vec3) -> MaterialPoint3 {
        let mut near = Vec::new();
        if p.iter().all(|x| x.is_finite()) {
            self.buckets.in_box(p, p, &mut near);
        }
        for &t in &near {
            let w = self.barycentric(t, p);
            if w.iter().all(|&x| x >= -INSIDE_TOLERANCE) {
                return MaterialPoint3 {
                    pos: p,
                    element: t as u32,
                    weights: w,
                };
            }
        }
        MaterialPoint3 {
            pos: p,
            element: u32::MAX,
            weights: [0.0; 4],
        }
    }

    /// The tetrahedra whose boxes come within `radius` of `p`, ascending.
    pub(crate) fn tetrahedra_near(&self, p: Vec3, radius: f64, out: &mut Vec<usize>) {
        self.buckets
            .in_box(p.map(|x| x - radius), p.map(|x| x + radius), out);
    }

    /// The nearest point of the tissue's boundary to `p`, its tetrahedron and weights there.
    pub fn nearest_boundary(&self, p: Vec3) -> (Vec3, usize, [f64; 4]) {
        let (proj, (face, _)) = self
            .boundary
            .surface
            .project_local_point_and_get_location(Vector::new(p[0], p[1], p[2]), false);
        let q = [proj.point.x, proj.point.y, proj.point.z];
        let t = self.boundary.tet_of_face[face as usize] as usize;
        // On a face of `t` the weights are in [0, 1] up to round-off; clamp so U stays an average.
        let mut w = self.barycentric(t, q).map(|x| x.max(0.0));
        let sum: f64 = w.iter().sum();
        w.iter_mut().for_each(|x| *x /= sum);
        (q, t, w)
    }

    /// The nodes and weights U is read with at `p`: its own tetrahedron inside the tissue, the
    /// nearest boundary point's outside (as in 2-D: a tip a little outside the entry sees the same
    /// dragged tissue as one a little inside).
    pub fn reads_at(&self, p: &MaterialPoint3) -> ([usize; 4], [f64; 4]) {
        let (element, weights) = if p.inside() {
            (p.element as usize, p.weights)
        } else {
            let (_, t, w) = self.nearest_boundary(p.pos);
            (t, w)
        };
        (self.mesh.tetrahedra[element], weights)
    }

    /// U(P) at a material point (zero in rigid mode), mm.
    pub fn displacement_at(&self, u: &[f64], p: &MaterialPoint3) -> Vec3 {
        if u.is_empty() {
            return [0.0; 3];
        }
        let (tet, w) = self.reads_at(p);
        let mut d = [0.0; 3];
        for k in 0..4 {
            for c in 0..3 {
                d[c] += w[k] * u[3 * tet[k] + c];
            }
        }
        d
    }

    /// φ(P) = P + U(P), mm.
    pub fn world(&self, u: &[f64], p: &MaterialPoint3) -> Vec3 {
        let d = self.displacement_at(u, p);
        [p.pos[0] + d[0], p.pos[1] + d[1], p.pos[2] + d[2]]
    }

    /// ∇U on tetrahedron `t` (constant on it): G[r][c] = ∂U_r/∂X_c.
    pub fn displacement_gradient(&self, t: usize, u: &[f64]) -> [[f64; 3]; 3] {
        let (tet, g) = (self.mesh.tetrahedra[t], &self.grads[t]);
        let mut out = [[0.0; 3]; 3];
        for (i, &v) in tet.iter().enumerate() {
            for r in 0..3 {
                for c in 0..3 {
                    out[r][c] += u[3 * v + r] * g[i][c];
                }
            }
        }
        out
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A box [0, a] × [0, b] × [0, c] of n cubes per side-length unit split into 6 tetrahedra each.
    pub(crate) fn block(size: Vec3, h: f64) -> TetMesh {
        let n = size.map(|s| (s / h).round().max(1.0) as usize);
        let id = |i: usize, j: usize, k: usize| (i * (n[1] + 1) + j) * (n[2] + 1) + k;
        let mut nodes = Vec::new();
        for i in 0..=n[0] {
            for j in 0..=n[1] {
                for k in 0..=n[2] {
                    nodes.push([
                        size[0] * i as f64 / n[0] as f64,
                        size[1] * j as f64 / n[1] as f64,
                        size[2] * k as f64 / n[2] as f64,
                    ]);
                }
            }
        }
        // The Kuhn split: 6 tetrahedra along the cube's main diagonal, conforming across cubes.
        let paths = [[0, 1, 2], [0, 2, 1], [1, 0, 2], [1, 2, 0], [2, 0, 1], [2, 1, 0]];
        let mut tets = Vec::new();
        for i in 0..n[0] {
            for j in 0..n[1] {
                for k in 0..n[2] {
                    for path in paths {
                        let mut c = [i, j, k];
                        let mut t = [id(c[0], c[1], c[2]); 4];
                        for (s, &axis) in path.iter().enumerate() {
                            c[axis] += 1;
                            t[s + 1] = id(c[0], c[1], c[2]);
                        }
                        tets.push(t);
                    }
                }
            }
        }
        TetMesh::new(nodes, tets).unwrap()
    }

    #[test]
    fn points_are_located_and_outside_points_read_the_nearest_boundary() {
        let tissue = Tissue3::new(Arc::new(block([4.0, 3.0, 2.0], 1.0)), vec![], true, 1.0).unwrap();
        for p in [[0.3, 0.4, 0.5], [3.9, 2.9, 1.9], [2.0, 1.0, 1.0], [0.0, 0.0, 0.0]] {
            let m = tissue.material_point(p);
            assert!(m.inside(), "{p:?}");
            let t = tissue.mesh().tetrahedra[m.element as usize];
            let q: Vec<f64> = (0..3)
                .map(|c| (0..4).map(|k| m.weights[k] * tissue.mesh().nodes[t[k]][c]).sum())
                .collect();
            assert!((0..3).all(|c| (q[c] - p[c]).abs() < 1e-13));
        }
        assert!(!tissue.material_point([4.1, 1.0, 1.0]).inside());
        assert!(!tissue.material_point([f64::NAN, 1.0, 1.0]).inside());
        let (q, _, w) = tissue.nearest_boundary([5.0, 1.5, 1.2]);
        assert!((q[0] - 4.0).abs() < 1e-13 && (q[1] - 1.5).abs() < 1e-13 && (q[2] - 1.2).abs() < 1e-13);
        assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-14);
    }

    #[test]
    fn a_linear_field_is_read_exactly() {
        let mesh = block([4.0, 3.0, 2.0], 1.0);
        // Held on x = 0 (the readings do not depend on which dofs are held).
        let held = (0..mesh.nodes.len())
            .filter(|&i| mesh.nodes[i][0] == 0.0)
            .flat_map(|i| [3 * i, 3 * i + 1, 3 * i + 2])
            .collect();
        let tissue = Tissue3::new(Arc::new(mesh), held, false, 1.0).unwrap();
        let a = [[0.01, -0.02, 0.005], [0.003, 0.02, -0.01], [-0.007, 0.004, 0.015]];
        let u: Vec<f64> = tissue
            .mesh()
            .nodes
            .iter()
            .flat_map(|p| (0..3).map(move |r| (0..3).map(|c| a[r][c] * p[c]).sum::<f64>()))
            .collect();
        let p = tissue.material_point([1.3, 2.2, 0.7]);
        let d = tissue.displacement_at(&u, &p);
        for r in 0..3 {
            let exact: f64 = (0..3).map(|c| a[r][c] * p.pos[c]).sum();
            assert!((d[r] - exact).abs() < 1e-15);
        }
        let g = tissue.displacement_gradient(p.element as usize, &u);
        assert!((0..3).all(|r| (0..3).all(|c| (g[r][c] - a[r][c]).abs() < 1e-14)));
    }
}
