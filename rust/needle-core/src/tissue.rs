//! The tissue: its mesh, its elasticity (none when rigid) and what is read of a displacement field
//! U over it (model §4). It knows nothing of the needle or the simulator; the kernel (`kernel`)
//! and the loads (`loads`) are functions of it.

use crate::error::Result;
use crate::fem::Elasticity;
use crate::mesh::{norm, sub, Mesh, Vec2};
use crate::state::MaterialPoint;
use std::sync::Arc;

/// A P1 triangle mesh of the tissue (material frame, mm) with its fixed nodes and, unless rigid,
/// its plane-strain elasticity. U has 2 dofs per node, (x0, y0, x1, …), mm.
#[derive(Debug)]
pub struct Tissue {
    mesh: Arc<Mesh>,
    /// `None` in rigid mode.
    elasticity: Option<Elasticity>,
    fixed_nodes: Vec<usize>,
    /// r_c, the radius of the tip's smoothing kernel, mm.
    kernel_radius: f64,
    /// Quadrature spacing for line loads along the shaft, mm.
    quad_spacing: f64,
    /// Largest centroid-to-vertex distance: how far a triangle can reach beyond its centroid, mm.
    max_circumradius: f64,
}

impl Tissue {
    /// The tissue of `mesh` held at `fixed_nodes`, with a kernel of radius `kernel_radius` (mm);
    /// sets up the stiffness (not yet factorised) unless `rigid`.
    pub fn new(mesh: Arc<Mesh>, fixed_nodes: Vec<usize>, rigid: bool, kernel_radius: f64) -> Result<Self> {
        let elasticity = if rigid {
            None
        } else {
            Some(Elasticity::new(mesh.clone(), &fixed_nodes)?)
        };
        let quad_spacing = 0.5 * mesh.mean_edge();
        let max_circumradius = mesh
            .triangles
            .iter()
            .zip(&mesh.centroids)
            .flat_map(|(tri, c)| tri.map(|v| norm(sub(mesh.nodes[v], *c))))
            .fold(0.0, f64::max);
        Ok(Self {
            mesh,
            elasticity,
            fixed_nodes,
            kernel_radius,
            quad_spacing,
            max_circumradius,
        })
    }

    pub fn mesh(&self) -> &Arc<Mesh> {
        &self.mesh
    }

    pub fn elasticity(&self) -> Option<&Elasticity> {
        self.elasticity.as_ref()
    }

    pub fn fixed_nodes(&self) -> &[usize] {
        &self.fixed_nodes
    }

    pub fn is_rigid(&self) -> bool {
        self.elasticity.is_none()
    }

    /// Length of U: 2 per node, 0 in rigid mode (U ≡ 0).
    pub fn n_dofs(&self) -> usize {
        if self.is_rigid() {
            0
        } else {
            2 * self.mesh.nodes.len()
        }
    }

    /// r_c, mm.
    pub fn kernel_radius(&self) -> f64 {
        self.kernel_radius
    }

    /// Quadrature spacing of line loads, mm.
    pub fn quad_spacing(&self) -> f64 {
        self.quad_spacing
    }

    /// Largest centroid-to-vertex distance of a triangle, mm.
    pub fn max_circumradius(&self) -> f64 {
        self.max_circumradius
    }

    /// Locates a material point.
    pub fn material_point(&self, p: Vec2) -> MaterialPoint {
        MaterialPoint::locate(&self.mesh, p)
    }

    /// The nodes and weights U is read with at `p`: its own element inside the tissue, the nearest
    /// boundary point's outside (see [`displacement_at`](Self::displacement_at)).
    pub fn reads_at(&self, p: &MaterialPoint) -> ([usize; 3], [f64; 3]) {
        let (element, weights) = if p.inside() {
            (p.element as usize, p.weights)
        } else {
            self.mesh.nearest(p.pos)
        };
        (self.mesh.triangles[element], weights)
    }

    /// U(P) at a material point (zero in rigid mode), mm. Outside the tissue U is extended by its
    /// value at the nearest point of the boundary: a tip that starts a little outside the entry
    /// must see the same dragged tissue as one a little inside (with U = 0 outside, the first
    /// cut's world length included the tissue's whole translation and the needle stalled a stage).
    pub fn displacement_at(&self, u: &[f64], p: &MaterialPoint) -> Vec2 {
        if u.is_empty() {
            return [0.0, 0.0];
        }
        let (tri, weights) = self.reads_at(p);
        let mut d = [0.0, 0.0];
        for k in 0..3 {
            d[0] += weights[k] * u[2 * tri[k]];
            d[1] += weights[k] * u[2 * tri[k] + 1];
        }
        d
    }

    /// φ(P) = P + U(P), the world position of a material point, mm.
    pub fn world(&self, u: &[f64], p: &MaterialPoint) -> Vec2 {
        let d = self.displacement_at(u, p);
        [p.pos[0] + d[0], p.pos[1] + d[1]]
    }
}
