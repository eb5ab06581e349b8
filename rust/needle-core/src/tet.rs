//! P1 tetrahedral meshes of a 3-D tissue (model §13): validated nodes and positively oriented
//! tetrahedra, with the same size guards as the triangle mesh (`mesh`).

use crate::error::{invalid, Result};
use crate::mesh::{check_mesh_size, first_repeat, MAX_NODES};

pub type Vec3 = [f64; 3];

/// Largest mesh in tetrahedra: a tetrahedral mesh has about 5 to 6.5 per node (6 in a cube grid
/// split into 6), so 8 per node leaves room without letting a corrupt file through.
pub const MAX_TETRAHEDRA: usize = 8 * MAX_NODES;

/// A tetrahedron whose volume is at most this fraction of the cube of its extent is degenerate:
/// the same relative threshold as a degenerate triangle in `mesh`.
const DEGENERATE_VOLUME: f64 = 1e-12;

/// A tetrahedral mesh (mm) with positively oriented tetrahedra: (p1 − p0, p2 − p0, p3 − p0) is a
/// right-handed frame, so every signed volume is positive.
#[derive(Debug, Clone)]
pub struct TetMesh {
    pub nodes: Vec<Vec3>,
    pub tetrahedra: Vec<[usize; 4]>,
    /// Volume of each tetrahedron, mm³ (> 0).
    pub volumes: Vec<f64>,
    /// How many tetrahedra were given inverted (negative volume) and reoriented by swapping their
    /// second and third nodes.
    pub reoriented: usize,
}

fn sub3(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

/// |a − b|, mm.
pub fn distance(a: Vec3, b: Vec3) -> f64 {
    let d = sub3(a, b);
    (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
}

/// det(p1 − p0, p2 − p0, p3 − p0) = 6 × the signed volume.
pub fn six_signed_volume(p: [Vec3; 4]) -> f64 {
    let (a, b, c) = (sub3(p[1], p[0]), sub3(p[2], p[0]), sub3(p[3], p[0]));
    a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0])
        + a[2] * (b[0] * c[1] - b[1] * c[0])
}

impl TetMesh {
    /// Builds a mesh from nodes (mm) and tetrahedra; rejects empty or oversized meshes, non-finite
    /// coordinates, nodes in no tetrahedron, indices out of range, degenerate (flat) and repeated
    /// tetrahedra. Inverted tetrahedra are reoriented and counted in [`TetMesh::reoriented`].
    pub fn new(nodes: Vec<Vec3>, mut tetrahedra: Vec<[usize; 4]>) -> Result<Self> {
        check_mesh_size(nodes.len(), tetrahedra.len(), "tetrahedra", MAX_TETRAHEDRA)?;
        if let Some(i) = nodes.iter().position(|p| p.iter().any(|x| !x.is_finite())) {
            return Err(invalid("nodes", format!("non-finite coordinate at node {i}")));
        }
        let mut used = vec![false; nodes.len()];
        for (t, tet) in tetrahedra.iter().enumerate() {
            if tet.iter().any(|&v| v >= nodes.len()) {
                return Err(invalid(
                    "tetrahedra",
                    format!("tetrahedron {t} refers to a missing node"),
                ));
            }
            tet.iter().for_each(|&v| used[v] = true);
        }
        if let Some(i) = used.iter().position(|&u| !u) {
            return Err(invalid("nodes", format!("node {i} belongs to no tetrahedron")));
        }
        let mut volumes = Vec::with_capacity(tetrahedra.len());
        let mut reoriented = 0;
        for (t, tet) in tetrahedra.iter_mut().enumerate() {
            let p = tet.map(|v| nodes[v]);
            let det = six_signed_volume(p);
            if !det.is_finite() {
                return Err(invalid(
                    "nodes",
                    format!("coordinates so large that the volume of tetrahedron {t} overflows"),
                ));
            }
            let scale = p
                .iter()
                .flat_map(|q| (0..3).map(move |k| (q[k] - p[0][k]).abs()))
                .fold(0.0, f64::max)
                .max(f64::MIN_POSITIVE);
            if det.abs() <= DEGENERATE_VOLUME * scale * scale * scale {
                return Err(invalid(
                    "tetrahedra",
                    format!("tetrahedron {t} is degenerate (zero volume)"),
                ));
            }
            if det < 0.0 {
                tet.swap(1, 2);
                reoriented += 1;
            }
            volumes.push(det.abs() / 6.0);
        }
        // The same tetrahedron twice would double its stiffness silently, as in `Mesh::new`.
        if let Some((t, first)) = first_repeat(&tetrahedra) {
            return Err(invalid(
                "tetrahedra",
                format!("tetrahedron {t} repeats tetrahedron {first}"),
            ));
        }
        Ok(Self {
            nodes,
            tetrahedra,
            volumes,
            reoriented,
        })
    }

    /// Gradients of the four barycentric (P1 shape) functions of tetrahedron `t`, constant on it
    /// (mm⁻¹): the rows of J⁻¹ for λ1..λ3, J = (p1 − p0, p2 − p0, p3 − p0), and −Σ for λ0.
    pub fn shape_gradients(&self, t: usize) -> [Vec3; 4] {
        let p = self.tetrahedra[t].map(|v| self.nodes[v]);
        let (a, b, c) = (sub3(p[1], p[0]), sub3(p[2], p[0]), sub3(p[3], p[0]));
        let det = six_signed_volume(p);
        // Rows of J⁻¹ (J with columns a, b, c) are the cross products of its other columns / det.
        let cross = |u: Vec3, v: Vec3| {
            [
                (u[1] * v[2] - u[2] * v[1]) / det,
                (u[2] * v[0] - u[0] * v[2]) / det,
                (u[0] * v[1] - u[1] * v[0]) / det,
            ]
        };
        let (g1, g2, g3) = (cross(b, c), cross(c, a), cross(a, b));
        let g0 = [0, 1, 2].map(|k| -(g1[k] + g2[k] + g3[k]));
        [g0, g1, g2, g3]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const UNIT: [Vec3; 4] = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];

    fn field(e: crate::CoreError) -> String {
        match e {
            crate::CoreError::InvalidInput { field, .. } => field,
            other => panic!("expected invalid input, got {other:?}"),
        }
    }

    #[test]
    fn inverted_tetrahedra_are_reoriented_and_counted() {
        let m = TetMesh::new(UNIT.to_vec(), vec![[0, 2, 1, 3]]).unwrap();
        assert_eq!(m.reoriented, 1);
        assert_eq!(m.tetrahedra[0], [0, 1, 2, 3]);
        assert!((m.volumes[0] - 1.0 / 6.0).abs() < 1e-15);
        assert_eq!(
            TetMesh::new(UNIT.to_vec(), vec![[0, 1, 2, 3]])
                .unwrap()
                .reoriented,
            0
        );
    }

    #[test]
    fn shape_gradients_reproduce_a_linear_function() {
        let nodes = vec![
            [0.1, 0.2, -0.3],
            [2.0, 0.1, 0.0],
            [0.3, 1.7, 0.2],
            [0.2, 0.4, 1.9],
        ];
        let m = TetMesh::new(nodes.clone(), vec![[0, 1, 2, 3]]).unwrap();
        let f = |p: Vec3| 2.0 * p[0] - 3.0 * p[1] + 0.5 * p[2] + 1.0;
        let g = m.shape_gradients(0);
        let grad: Vec<f64> = (0..3)
            .map(|k| (0..4).map(|i| g[i][k] * f(nodes[i])).sum())
            .collect();
        for (a, b) in grad.iter().zip([2.0, -3.0, 0.5]) {
            assert!((a - b).abs() < 1e-13, "{a} vs {b}");
        }
    }

    #[test]
    fn rejects_bad_meshes_naming_the_field() {
        let flat = vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.0]];
        assert_eq!(
            field(TetMesh::new(flat, vec![[0, 1, 2, 3]]).unwrap_err()),
            "tetrahedra"
        );
        assert_eq!(
            field(TetMesh::new(UNIT.to_vec(), vec![[0, 1, 2, 4]]).unwrap_err()),
            "tetrahedra"
        );
        assert_eq!(
            field(TetMesh::new(UNIT.to_vec(), vec![]).unwrap_err()),
            "tetrahedra"
        );
        assert_eq!(
            field(TetMesh::new(vec![], vec![[0, 1, 2, 3]]).unwrap_err()),
            "nodes"
        );
        let mut extra = UNIT.to_vec();
        extra.push([5.0, 5.0, 5.0]);
        assert_eq!(
            field(TetMesh::new(extra, vec![[0, 1, 2, 3]]).unwrap_err()),
            "nodes"
        );
        let mut nan = UNIT.to_vec();
        nan[1][2] = f64::NAN;
        assert_eq!(field(TetMesh::new(nan, vec![[0, 1, 2, 3]]).unwrap_err()), "nodes");
        assert_eq!(
            field(TetMesh::new(UNIT.to_vec(), vec![[0, 1, 2, 3], [3, 2, 1, 0]]).unwrap_err()),
            "tetrahedra"
        );
        let huge = UNIT.map(|p| p.map(|x| 1e300 * x)).to_vec();
        assert_eq!(
            field(TetMesh::new(huge, vec![[0, 1, 2, 3]]).unwrap_err()),
            "nodes"
        );
        let big = vec![[0.0; 3]; MAX_NODES + 1];
        assert_eq!(field(TetMesh::new(big, vec![[0, 1, 2, 3]]).unwrap_err()), "nodes");
        assert_eq!(
            field(TetMesh::new(UNIT.to_vec(), vec![[0, 1, 2, 3]; MAX_TETRAHEDRA + 1]).unwrap_err()),
            "tetrahedra"
        );
    }
}
