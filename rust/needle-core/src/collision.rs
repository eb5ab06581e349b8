//! Static polygons in the tissue (material) frame: obstacles, the target, the tissue outline.
//! Queries go through parry.

use crate::mesh::Vec2;
use parry2d_f64::math::Vector2;
use parry2d_f64::utils::{point_in_poly2d, segments_intersection2d};

fn v(p: Vec2) -> Vector2 {
    Vector2::new(p[0], p[1])
}

/// A simple polygon (either orientation, closing vertex not repeated), mm.
#[derive(Debug, Clone, PartialEq)]
pub struct Polygon {
    vertices: Vec<Vector2>,
}

impl Polygon {
    pub fn new(vertices: &[Vec2]) -> Self {
        Self {
            vertices: vertices.iter().map(|&p| v(p)).collect(),
        }
    }

    pub fn vertices(&self) -> Vec<Vec2> {
        self.vertices.iter().map(|q| [q.x, q.y]).collect()
    }

    pub fn contains(&self, p: Vec2) -> bool {
        point_in_poly2d(v(p), &self.vertices)
    }

    /// Whether the segment (a, b) touches the polygon: crosses its boundary or lies inside.
    pub fn intersects_segment(&self, a: Vec2, b: Vec2) -> bool {
        if self.contains(a) || self.contains(b) {
            return true;
        }
        let n = self.vertices.len();
        (0..n).any(|i| {
            segments_intersection2d(v(a), v(b), self.vertices[i], self.vertices[(i + 1) % n], 1e-12).is_some()
        })
    }

    /// Area centroid.
    pub fn centroid(&self) -> Vec2 {
        let n = self.vertices.len();
        let (mut a, mut cx, mut cy) = (0.0, 0.0, 0.0);
        for i in 0..n {
            let (p, q) = (self.vertices[i], self.vertices[(i + 1) % n]);
            let cross = p.x * q.y - q.x * p.y;
            a += cross;
            cx += (p.x + q.x) * cross;
            cy += (p.y + q.y) * cross;
        }
        [cx / (3.0 * a), cy / (3.0 * a)]
    }
}

/// The target region in the tissue frame.
#[derive(Debug, Clone, PartialEq)]
pub enum Target {
    Disc { center: Vec2, radius: f64 },
    Polygon(Polygon),
}

impl Target {
    pub fn contains(&self, p: Vec2) -> bool {
        match self {
            Target::Disc { center, radius } => (p[0] - center[0]).hypot(p[1] - center[1]) <= *radius,
            Target::Polygon(poly) => poly.contains(p),
        }
    }

    pub fn center(&self) -> Vec2 {
        match self {
            Target::Disc { center, .. } => *center,
            Target::Polygon(poly) => poly.centroid(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn segment_queries_against_a_non_convex_polygon() {
        // An L shape.
        let l = Polygon::new(&[
            [0.0, 0.0],
            [4.0, 0.0],
            [4.0, 1.0],
            [1.0, 1.0],
            [1.0, 4.0],
            [0.0, 4.0],
        ]);
        assert!(l.contains([0.5, 3.0]));
        assert!(!l.contains([2.0, 2.0]));
        assert!(!l.intersects_segment([2.0, 2.0], [3.0, 3.0]));
        assert!(l.intersects_segment([2.0, 2.0], [2.0, 0.5]), "end inside");
        assert!(l.intersects_segment([-1.0, 2.0], [2.0, 2.0]), "crosses the arm");
        assert!(l.intersects_segment([0.2, 0.2], [0.3, 0.3]), "wholly inside");
        let c = l.centroid();
        // Two rectangles: 4×1 (centre (2, .5)) and 1×3 (centre (.5, 2.5)).
        assert!((c[0] - (4.0 * 2.0 + 3.0 * 0.5) / 7.0).abs() < 1e-12);
        assert!((c[1] - (4.0 * 0.5 + 3.0 * 2.5) / 7.0).abs() < 1e-12);
    }
}
