//! Closed surfaces in the tissue's material frame (model §14): the obstacles and the target of a
//! 3-D scene, apart from the FEM mesh, so a collision with a thin vessel does not depend on the
//! tetrahedra's stair-steps. Queries go through parry3d.

use crate::error::{invalid, Result};
use crate::tet::Vec3;
use parry3d_f64::math::Vector;
use parry3d_f64::query::{PointQuery, Ray, RayCast};
use parry3d_f64::shape::{TriMesh, TriMeshFlags};
use std::collections::HashMap;

/// Most triangles of one surface: a marching-cubes surface of a whole organ at 1 mm has about a
/// million; more is a corrupt or unsimplified input.
pub const MAX_SURFACE_TRIANGLES: usize = 4_000_000;

fn v(p: Vec3) -> Vector {
    Vector::new(p[0], p[1], p[2])
}

/// A closed, outward-oriented triangle surface (mm). Inward-oriented input is flipped; an open or
/// non-manifold one is refused, since inside and outside would mean nothing.
#[derive(Debug, Clone)]
pub struct Surface {
    mesh: TriMesh,
    /// The enclosed volume, mm³ (> 0).
    volume: f64,
    centroid: Vec3,
}

impl PartialEq for Surface {
    fn eq(&self, other: &Self) -> bool {
        self.mesh.vertices() == other.mesh.vertices() && self.mesh.indices() == other.mesh.indices()
    }
}

impl Surface {
    /// `field` names the input in errors (`"obstacles[2]"`).
    pub fn new(vertices: &[Vec3], triangles: &[[usize; 3]], field: &str) -> Result<Self> {
        if triangles.is_empty() || triangles.len() > MAX_SURFACE_TRIANGLES {
            return Err(invalid(
                field,
                format!(
                    "must have between 1 and {MAX_SURFACE_TRIANGLES} triangles, got {}",
                    triangles.len()
                ),
            ));
        }
        if let Some(i) = vertices.iter().position(|p| p.iter().any(|x| !x.is_finite())) {
            return Err(invalid(field, format!("vertex {i} is not finite")));
        }
        let mut edges: HashMap<(usize, usize), u32> = HashMap::with_capacity(3 * triangles.len() / 2);
        let (mut six_volume, mut moment) = (0.0, [0.0; 3]);
        for (t, tri) in triangles.iter().enumerate() {
            if tri.iter().any(|&i| i >= vertices.len())
                || tri[0] == tri[1]
                || tri[1] == tri[2]
                || tri[0] == tri[2]
            {
                return Err(invalid(
                    field,
                    format!("triangle {t} has a missing or repeated vertex"),
                ));
            }
            for k in 0..3 {
                let (a, b) = (tri[k], tri[(k + 1) % 3]);
                *edges.entry((a.min(b), a.max(b))).or_insert(0) += 1;
            }
            let [a, b, c] = tri.map(|i| vertices[i]);
            let det = a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0])
                + a[2] * (b[0] * c[1] - b[1] * c[0]);
            six_volume += det;
            for k in 0..3 {
                moment[k] += det * (a[k] + b[k] + c[k]) / 4.0;
            }
        }
        if edges.values().any(|&n| n != 2) {
            return Err(invalid(
                field,
                "is not a closed surface: some edge does not belong to exactly two triangles",
            ));
        }
        if six_volume == 0.0 || !six_volume.is_finite() {
            return Err(invalid(field, "encloses no volume"));
        }
        let flip = six_volume < 0.0;
        let indices: Vec<[u32; 3]> = triangles
            .iter()
            .map(|t| {
                let t = t.map(|i| i as u32);
                if flip {
                    [t[0], t[2], t[1]]
                } else {
                    t
                }
            })
            .collect();
        let centroid = moment.map(|m| m / six_volume);
        let mesh = TriMesh::with_flags(
            vertices.iter().map(|&p| v(p)).collect(),
            indices,
            TriMeshFlags::ORIENTED,
        )
        .map_err(|e| invalid(field, format!("is not a valid triangle mesh: {e}")))?;
        Ok(Self {
            mesh,
            volume: six_volume.abs() / 6.0,
            centroid,
        })
    }

    pub fn vertices(&self) -> Vec<Vec3> {
        self.mesh.vertices().iter().map(|q| [q.x, q.y, q.z]).collect()
    }

    /// Triangles, outward-oriented.
    pub fn triangles(&self) -> Vec<[usize; 3]> {
        self.mesh
            .indices()
            .iter()
            .map(|t| t.map(|i| i as usize))
            .collect()
    }

    pub fn volume(&self) -> f64 {
        self.volume
    }

    /// The centroid of the enclosed volume.
    pub fn centroid(&self) -> Vec3 {
        self.centroid
    }

    /// Whether `p` is inside or on the surface.
    pub fn contains(&self, p: Vec3) -> bool {
        self.mesh.contains_local_point(v(p))
    }

    /// Whether the segment (a, b) touches the enclosed region: crosses the surface or lies inside.
    pub fn intersects_segment(&self, a: Vec3, b: Vec3) -> bool {
        if self.contains(a) || self.contains(b) {
            return true;
        }
        let (va, vb) = (v(a), v(b));
        self.mesh
            .cast_local_ray(&Ray::new(va, vb - va), 1.0, false)
            .is_some()
    }

    /// The nearest point of the surface to `p` and whether `p` is inside.
    pub fn nearest(&self, p: Vec3) -> (Vec3, bool) {
        let inside = self.contains(p);
        let q = self.mesh.project_local_point(v(p), false).point;
        ([q.x, q.y, q.z], inside)
    }
}

/// The target region of a 3-D scene in the material frame.
#[derive(Debug, Clone, PartialEq)]
pub enum Target3 {
    Sphere { center: Vec3, radius: f64 },
    Surface(Box<Surface>),
}

impl Target3 {
    pub fn contains(&self, p: Vec3) -> bool {
        match self {
            Target3::Sphere { center, radius } => {
                (0..3).map(|k| (p[k] - center[k]).powi(2)).sum::<f64>() <= radius * radius
            }
            Target3::Surface(s) => s.contains(p),
        }
    }

    pub fn center(&self) -> Vec3 {
        match self {
            Target3::Sphere { center, .. } => *center,
            Target3::Surface(s) => s.centroid(),
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// An axis-aligned box [lo, hi] as 12 outward triangles.
    pub(crate) fn cuboid(lo: Vec3, hi: Vec3) -> (Vec<Vec3>, Vec<[usize; 3]>) {
        let c = |i: usize| {
            [
                [lo, hi][i & 1][0],
                [lo, hi][(i >> 1) & 1][1],
                [lo, hi][(i >> 2) & 1][2],
            ]
        };
        let vertices: Vec<Vec3> = (0..8).map(c).collect();
        // Faces as quads (outward by the right-hand rule), split in two.
        let quads = [
            [0, 2, 3, 1], // z = lo
            [4, 5, 7, 6], // z = hi
            [0, 1, 5, 4], // y = lo
            [2, 6, 7, 3], // y = hi
            [0, 4, 6, 2], // x = lo
            [1, 3, 7, 5], // x = hi
        ];
        let triangles = quads
            .iter()
            .flat_map(|q| [[q[0], q[1], q[2]], [q[0], q[2], q[3]]])
            .collect();
        (vertices, triangles)
    }

    #[test]
    fn a_box_contains_meets_and_measures() {
        let (v, t) = cuboid([0.0, 0.0, 0.0], [2.0, 1.0, 1.0]);
        let s = Surface::new(&v, &t, "obstacles[0]").unwrap();
        assert!((s.volume() - 2.0).abs() < 1e-14);
        assert!((0..3).all(|k| (s.centroid()[k] - [1.0, 0.5, 0.5][k]).abs() < 1e-14));
        assert!(s.contains([1.0, 0.5, 0.5]));
        assert!(!s.contains([3.0, 0.5, 0.5]));
        assert!(
            s.intersects_segment([-1.0, 0.5, 0.5], [3.0, 0.5, 0.5]),
            "passes through"
        );
        assert!(
            s.intersects_segment([1.0, 0.5, 0.5], [1.2, 0.5, 0.5]),
            "wholly inside"
        );
        assert!(
            !s.intersects_segment([-1.0, 2.0, 0.5], [3.0, 2.0, 0.5]),
            "passes beside"
        );
        assert!(
            !s.intersects_segment([-1.0, 0.5, 0.5], [-0.1, 0.5, 0.5]),
            "stops short"
        );
        let (q, inside) = s.nearest([1.0, 0.5, 3.0]);
        assert!(!inside && (q[2] - 1.0).abs() < 1e-14);
        // The same box given inward is flipped, not turned inside out.
        let inward: Vec<[usize; 3]> = t.iter().map(|f| [f[0], f[2], f[1]]).collect();
        let s2 = Surface::new(&v, &inward, "target").unwrap();
        assert!(s2.contains([1.0, 0.5, 0.5]) && !s2.contains([3.0, 0.5, 0.5]));
    }

    #[test]
    fn open_or_broken_surfaces_are_refused_naming_the_field() {
        let (v, mut t) = cuboid([0.0; 3], [1.0; 3]);
        t.pop();
        let e = Surface::new(&v, &t, "obstacles[1]").unwrap_err();
        assert!(matches!(e, crate::CoreError::InvalidInput { ref field, .. } if field == "obstacles[1]"));
        assert!(Surface::new(&v, &[], "target").is_err());
        assert!(Surface::new(&v, &[[0, 1, 9]], "target").is_err());
        let mut nan = v.clone();
        nan[0][1] = f64::NAN;
        assert!(Surface::new(&nan, &cuboid([0.0; 3], [1.0; 3]).1, "target").is_err());
    }
}
