//! P1 triangle meshes: generation by constrained Delaunay refinement (spade) and point location.

use crate::error::{invalid, Result};
use spade::{AngleLimit, ConstrainedDelaunayTriangulation, Point2, RefinementParameters, Triangulation};

pub type Vec2 = [f64; 2];

/// Largest mesh the core builds or accepts, in nodes: every entry point (the mesher, user meshes,
/// the simulator) goes through [`Mesh::new`] or [`Mesh::from_polygon`], which check it, the
/// mesher before it allocates anything.
pub const MAX_NODES: usize = 200_000;
/// Largest mesh in triangles (a planar triangulation has fewer than two per node).
pub const MAX_TRIANGLES: usize = 2 * MAX_NODES;
/// Largest polygon coordinate, mm (1 km): far beyond any tissue, far inside spade's range.
pub const MAX_COORDINATE: f64 = 1e6;
/// Smallest non-zero polygon coordinate relative to the polygon's extent: spade cannot take
/// subnormal-scale coordinates, and nothing physical is that close to, yet not at, the origin.
pub const MIN_RELATIVE_COORDINATE: f64 = 1e-12;

/// Nodes the mesher makes for `polygon` at `element_size`: about 1.9 A / h² inside (30°
/// refinement with triangles at most the area of an equilateral one of side h) plus the boundary
/// points, perimeter / h. Cheap, so that a too-fine mesh is refused before it is built.
pub fn estimated_nodes(polygon: &[Vec2], element_size: f64) -> f64 {
    let n = polygon.len();
    let (mut area, mut perimeter) = (0.0, 0.0);
    for i in 0..n {
        let (a, b) = (polygon[i], polygon[(i + 1) % n]);
        area += 0.5 * (a[0] * b[1] - b[0] * a[1]);
        perimeter += (b[0] - a[0]).hypot(b[1] - a[1]);
    }
    1.9 * area.abs() / (element_size * element_size) + perimeter / element_size
}

/// a − b.
pub fn sub(a: Vec2, b: Vec2) -> Vec2 {
    [a[0] - b[0], a[1] - b[1]]
}

/// The corners [lo, hi] of the axis-aligned box around `points` (±∞ for none).
pub fn bounding_box(points: &[Vec2]) -> [Vec2; 2] {
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for p in points {
        for k in 0..2 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    [lo, hi]
}

/// |a|.
pub fn norm(a: Vec2) -> f64 {
    a[0].hypot(a[1])
}

/// A triangle mesh with counter-clockwise triangles and a uniform-grid point locator.
#[derive(Debug, Clone)]
pub struct Mesh {
    pub nodes: Vec<Vec2>,
    pub triangles: Vec<[usize; 3]>,
    /// Signed (positive) area of each triangle, mm².
    pub areas: Vec<f64>,
    pub centroids: Vec<Vec2>,
    grid: Grid,
}

/// Uniform grid over the bounding box; each cell lists the triangles whose bounding box meets it.
#[derive(Debug, Clone)]
struct Grid {
    origin: Vec2,
    cell: f64,
    nx: usize,
    ny: usize,
    start: Vec<usize>,
    items: Vec<usize>,
}

/// Barycentric coordinates of `p` in triangle (a, b, c).
/// The point of triangle (a, b, c) closest to `p`.
fn closest_on_triangle(a: Vec2, b: Vec2, c: Vec2, p: Vec2) -> Vec2 {
    let w = barycentric(a, b, c, p);
    if w.iter().all(|&x| x >= 0.0) {
        return p;
    }
    let on_segment = |u: Vec2, v: Vec2| {
        let e = [v[0] - u[0], v[1] - u[1]];
        let len2 = e[0] * e[0] + e[1] * e[1];
        let s = if len2 > 0.0 {
            (((p[0] - u[0]) * e[0] + (p[1] - u[1]) * e[1]) / len2).clamp(0.0, 1.0)
        } else {
            0.0
        };
        [u[0] + s * e[0], u[1] + s * e[1]]
    };
    let dist2 = |q: Vec2| (q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2);
    [on_segment(a, b), on_segment(b, c), on_segment(c, a)]
        .into_iter()
        .min_by(|x, y| dist2(*x).total_cmp(&dist2(*y)))
        .expect("three edges")
}

pub fn barycentric(a: Vec2, b: Vec2, c: Vec2, p: Vec2) -> [f64; 3] {
    let det = (b[0] - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (b[1] - a[1]);
    let l1 = ((p[0] - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (p[1] - a[1])) / det;
    let l2 = ((b[0] - a[0]) * (p[1] - a[1]) - (p[0] - a[0]) * (b[1] - a[1])) / det;
    [1.0 - l1 - l2, l1, l2]
}

fn signed_area(a: Vec2, b: Vec2, c: Vec2) -> f64 {
    0.5 * ((b[0] - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (b[1] - a[1]))
}

/// The size guard of every mesh, named by its `elements` ("triangles", "tetrahedra"): refuses an
/// empty mesh and one beyond [`MAX_NODES`] or `max_elements`.
pub(crate) fn check_mesh_size(nodes: usize, elements: usize, name: &str, max_elements: usize) -> Result<()> {
    if nodes == 0 {
        return Err(invalid("nodes", "empty mesh"));
    }
    if elements == 0 {
        return Err(invalid(name, "empty mesh"));
    }
    if nodes > MAX_NODES {
        return Err(invalid(
            "nodes",
            format!("{nodes} nodes, more than the limit of {MAX_NODES}"),
        ));
    }
    if elements > max_elements {
        return Err(invalid(
            name,
            format!("{elements} {name}, more than the limit of {max_elements}"),
        ));
    }
    Ok(())
}

/// The first element that has the same nodes as an earlier one, in any order: (it, the earlier).
pub(crate) fn first_repeat<const K: usize>(elements: &[[usize; K]]) -> Option<(usize, usize)> {
    let mut seen = std::collections::HashMap::with_capacity(elements.len());
    for (t, element) in elements.iter().enumerate() {
        let mut key = *element;
        key.sort_unstable();
        if let Some(first) = seen.insert(key, t) {
            return Some((t, first));
        }
    }
    None
}

impl Mesh {
    /// Builds a mesh from nodes (mm) and triangles; rejects empty, out-of-range, degenerate or
    /// clockwise (inverted) triangles.
    pub fn new(nodes: Vec<Vec2>, triangles: Vec<[usize; 3]>) -> Result<Self> {
        check_mesh_size(nodes.len(), triangles.len(), "triangles", MAX_TRIANGLES)?;
        for (i, p) in nodes.iter().enumerate() {
            if !p[0].is_finite() || !p[1].is_finite() {
                return Err(invalid("nodes", format!("non-finite coordinate at node {i}")));
            }
        }
        let mut used = vec![false; nodes.len()];
        for tri in &triangles {
            for &v in tri {
                if v < used.len() {
                    used[v] = true;
                }
            }
        }
        if let Some(i) = used.iter().position(|&u| !u) {
            return Err(invalid("nodes", format!("node {i} belongs to no triangle")));
        }
        let mut areas = Vec::with_capacity(triangles.len());
        let mut centroids = Vec::with_capacity(triangles.len());
        for (t, tri) in triangles.iter().enumerate() {
            if tri.iter().any(|&v| v >= nodes.len()) {
                return Err(invalid(
                    "triangles",
                    format!("triangle {t} refers to a missing node"),
                ));
            }
            let [a, b, c] = tri.map(|v| nodes[v]);
            let area = signed_area(a, b, c);
            let scale = [a, b, c]
                .iter()
                .map(|q| (q[0] - a[0]).abs().max((q[1] - a[1]).abs()))
                .fold(0.0, f64::max)
                .max(f64::MIN_POSITIVE);
            if area.abs() <= 1e-12 * scale * scale {
                return Err(invalid("triangles", format!("triangle {t} is degenerate")));
            }
            if area < 0.0 {
                return Err(invalid(
                    "triangles",
                    format!("triangle {t} is inverted (clockwise)"),
                ));
            }
            areas.push(area);
            centroids.push([(a[0] + b[0] + c[0]) / 3.0, (a[1] + b[1] + c[1]) / 3.0]);
        }
        // The same triangle twice would double its stiffness (and halve the displacement) silently.
        if let Some((t, first)) = first_repeat(&triangles) {
            return Err(invalid(
                "triangles",
                format!("triangle {t} repeats triangle {first}"),
            ));
        }
        let grid = Grid::build(&nodes, &triangles, &areas);
        Ok(Self {
            nodes,
            triangles,
            areas,
            centroids,
            grid,
        })
    }

    /// Meshes a simple polygon (mm) into triangles of edge length about `element_size` with a
    /// 30° minimum angle (Ruppert/Chew refinement in spade). Boundary edges are split evenly first
    /// so the boundary spacing matches the interior.
    pub fn from_polygon(polygon: &[Vec2], element_size: f64) -> Result<Self> {
        check_simple_polygon(polygon)?;
        if !(element_size.is_finite() && element_size > 0.0) {
            return Err(invalid(
                "element_size",
                format!("must be a positive number, got {element_size}"),
            ));
        }
        let estimate = estimated_nodes(polygon, element_size);
        if estimate.is_nan() || estimate > MAX_NODES as f64 {
            return Err(invalid(
                "element_size",
                format!("too small: the mesh would have about {estimate:.3e} nodes, more than the limit of {MAX_NODES} (got {element_size})"),
            ));
        }
        let mut boundary = Vec::new();
        let n = polygon.len();
        for i in 0..n {
            let (a, b) = (polygon[i], polygon[(i + 1) % n]);
            let len = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt();
            let pieces = (len / element_size).ceil().max(1.0) as usize;
            for k in 0..pieces {
                let s = k as f64 / pieces as f64;
                boundary.push(Point2::new(a[0] + s * (b[0] - a[0]), a[1] + s * (b[1] - a[1])));
            }
        }
        let mut cdt = ConstrainedDelaunayTriangulation::<Point2<f64>>::new();
        cdt.add_constraint_edges(boundary, true)
            .map_err(|e| invalid("polygon", format!("cannot be triangulated ({e:?}): coordinates must be 0 or within [{MIN_RELATIVE_COORDINATE:e} x extent, {MAX_COORDINATE:e}] mm")))?;
        let area_target = 3f64.sqrt() / 4.0 * element_size * element_size;
        let poly_area: f64 = (0..n)
            .map(|i| {
                let (a, b) = (polygon[i], polygon[(i + 1) % n]);
                0.5 * (a[0] * b[1] - b[0] * a[1])
            })
            .sum::<f64>()
            .abs();
        let expected = (2.0 * poly_area / area_target) as usize + 4 * cdt.num_vertices();
        let result = cdt.refine(
            RefinementParameters::<f64>::new()
                .exclude_outer_faces(true)
                .with_angle_limit(AngleLimit::from_deg(30.0))
                .with_max_allowed_area(area_target)
                .with_max_additional_vertices((4 * expected + 1000).min(MAX_NODES)),
        );
        if !result.refinement_complete {
            return Err(invalid("element_size", "mesh refinement did not complete"));
        }
        let excluded: std::collections::HashSet<_> = result.excluded_faces.iter().copied().collect();
        let nodes: Vec<Vec2> = cdt.vertices().map(|v| [v.position().x, v.position().y]).collect();
        let mut used = vec![false; nodes.len()];
        let mut triangles = Vec::new();
        for face in cdt.inner_faces() {
            if excluded.contains(&face.fix()) {
                continue;
            }
            let mut tri = face.vertices().map(|v| v.fix().index());
            if signed_area(nodes[tri[0]], nodes[tri[1]], nodes[tri[2]]) < 0.0 {
                tri.swap(1, 2);
            }
            tri.iter().for_each(|&v| used[v] = true);
            triangles.push(tri);
        }
        // Drop vertices that ended up only in excluded (outer) faces and renumber.
        let mut new_index = vec![usize::MAX; nodes.len()];
        let mut kept = Vec::new();
        for (i, p) in nodes.iter().enumerate() {
            if used[i] {
                new_index[i] = kept.len();
                kept.push(*p);
            }
        }
        for tri in &mut triangles {
            *tri = tri.map(|v| new_index[v]);
        }
        Mesh::new(kept, triangles)
    }

    /// Characteristic element size: the square root of the mean triangle area × 2.
    pub fn mean_edge(&self) -> f64 {
        (2.0 * self.areas.iter().sum::<f64>() / self.areas.len() as f64).sqrt()
    }

    /// The triangle containing `p` and its barycentric coordinates (clamped to the triangle for
    /// points on an edge within round-off), or `None` outside the mesh.
    pub fn locate(&self, p: Vec2) -> Option<(usize, [f64; 3])> {
        let tol = 1e-9;
        let mut best: Option<(usize, [f64; 3], f64)> = None;
        for &t in self.grid.cell_items(p)? {
            let [a, b, c] = self.triangles[t].map(|v| self.nodes[v]);
            let w = barycentric(a, b, c, p);
            let m = w[0].min(w[1]).min(w[2]);
            if m >= -tol && best.is_none_or(|(_, _, bm)| m > bm) {
                best = Some((t, w, m));
            }
        }
        best.map(|(t, w, _)| {
            let w = w.map(|x| x.max(0.0));
            let s = w[0] + w[1] + w[2];
            (t, w.map(|x| x / s))
        })
    }

    /// The point of the mesh closest to `p`, as (triangle, barycentric weights): `locate` for a
    /// point inside, else the nearest point of the boundary, so that fields interpolated there
    /// extend continuously outside the mesh.
    pub fn nearest(&self, p: Vec2) -> (usize, [f64; 3]) {
        if let Some(found) = self.locate(p) {
            return found;
        }
        let g = &self.grid;
        let (ci, cj) = g.cell_of(p);
        let mut best: Option<(f64, usize, Vec2)> = None;
        let rings = g.nx.max(g.ny);
        for r in 0..=rings {
            let (i0, i1) = (ci.saturating_sub(r), (ci + r).min(g.nx - 1));
            let (j0, j1) = (cj.saturating_sub(r), (cj + r).min(g.ny - 1));
            for j in j0..=j1 {
                for i in i0..=i1 {
                    if i != i0 && i != i1 && j != j0 && j != j1 {
                        continue; // inner cells were searched in earlier rings
                    }
                    for &t in g.items_at(i, j) {
                        let [a, b, c] = self.triangles[t].map(|v| self.nodes[v]);
                        let q = closest_on_triangle(a, b, c, p);
                        let d = (q[0] - p[0]).hypot(q[1] - p[1]);
                        if best.is_none_or(|(bd, _, _)| d < bd) {
                            best = Some((d, t, q));
                        }
                    }
                }
            }
            // Cells beyond ring r are at least r cells away from p's cell.
            if let Some((d, _, _)) = best {
                if d <= r as f64 * g.cell {
                    break;
                }
            }
        }
        let (_, t, q) = best.expect("a mesh has triangles");
        let [a, b, c] = self.triangles[t].map(|v| self.nodes[v]);
        let w = barycentric(a, b, c, q).map(|x| x.max(0.0));
        let s = w[0] + w[1] + w[2];
        (t, w.map(|x| x / s))
    }

    /// Triangles whose centroid lies within `radius` of `p`, each reported once.
    pub fn triangles_near(&self, p: Vec2, radius: f64, out: &mut Vec<usize>) {
        out.clear();
        let g = &self.grid;
        let (i0, j0) = g.cell_of([p[0] - radius, p[1] - radius]);
        let (i1, j1) = g.cell_of([p[0] + radius, p[1] + radius]);
        for j in j0..=j1 {
            for i in i0..=i1 {
                for &t in g.items_at(i, j) {
                    let c = self.centroids[t];
                    // A triangle sits in several cells: count it only in its centroid's cell.
                    if g.cell_of(c) != (i, j) {
                        continue;
                    }
                    if (c[0] - p[0]).powi(2) + (c[1] - p[1]).powi(2) <= radius * radius {
                        out.push(t);
                    }
                }
            }
        }
    }

    /// Whether the node lies on segment (a, b) within `tol` (mm).
    pub fn nodes_on_segment(&self, a: Vec2, b: Vec2, tol: f64) -> Vec<usize> {
        let d = [b[0] - a[0], b[1] - a[1]];
        let len2 = d[0] * d[0] + d[1] * d[1];
        (0..self.nodes.len())
            .filter(|&i| {
                let p = self.nodes[i];
                let s = (((p[0] - a[0]) * d[0] + (p[1] - a[1]) * d[1]) / len2).clamp(0.0, 1.0);
                let q = [a[0] + s * d[0] - p[0], a[1] + s * d[1] - p[1]];
                (q[0] * q[0] + q[1] * q[1]).sqrt() <= tol
            })
            .collect()
    }
}

/// Rejects polygons spade cannot take as a closed constraint loop: fewer than 3 vertices,
/// non-finite, out-of-range or repeated vertices, edges that cross (spade would panic), or zero
/// area. Crossing edges are looked for before the area, since a bow tie's signed area is zero.
pub fn check_simple_polygon(polygon: &[Vec2]) -> Result<()> {
    use parry2d_f64::math::Vector2;
    use parry2d_f64::utils::segments_intersection2d;
    let n = polygon.len();
    if n < 3 {
        return Err(invalid("polygon", format!("needs at least 3 vertices, got {n}")));
    }
    if let Some(i) = polygon
        .iter()
        .position(|p| !p[0].is_finite() || !p[1].is_finite())
    {
        return Err(invalid("polygon", format!("non-finite vertex {i}")));
    }
    let extent = polygon
        .iter()
        .fold(0.0f64, |m, p| m.max(p[0].abs()).max(p[1].abs()));
    if extent > MAX_COORDINATE {
        return Err(invalid(
            "polygon",
            format!("coordinate {extent:e} mm is beyond the limit of {MAX_COORDINATE:e} mm"),
        ));
    }
    for (i, p) in polygon.iter().enumerate() {
        for &x in p {
            if x != 0.0 && x.abs() < MIN_RELATIVE_COORDINATE * extent {
                return Err(invalid(
                    "polygon",
                    format!("vertex {i} has coordinate {x:e}, not 0 but below {MIN_RELATIVE_COORDINATE:e} x the polygon's extent ({extent:e} mm): round it to 0"),
                ));
            }
        }
    }
    let v = |i: usize| Vector2::new(polygon[i % n][0], polygon[i % n][1]);
    for i in 0..n {
        if polygon[i] == polygon[(i + 1) % n] {
            return Err(invalid("polygon", format!("vertex {i} repeats the next one")));
        }
    }
    for i in 0..n {
        for j in i + 1..n {
            let adjacent = j == i + 1 || (i == 0 && j == n - 1);
            if adjacent {
                continue;
            }
            if segments_intersection2d(v(i), v(i + 1), v(j), v(j + 1), 0.0).is_some() {
                return Err(invalid(
                    "polygon",
                    format!("is self-intersecting (edges {i} and {j} meet)"),
                ));
            }
        }
    }
    let area: f64 = (0..n)
        .map(|i| 0.5 * (polygon[i][0] * polygon[(i + 1) % n][1] - polygon[(i + 1) % n][0] * polygon[i][1]))
        .sum();
    if area.abs() <= 1e-12 * extent.max(1e-300) * extent.max(1e-300) {
        return Err(invalid("polygon", "has zero area"));
    }
    Ok(())
}

impl Grid {
    fn build(nodes: &[Vec2], triangles: &[[usize; 3]], areas: &[f64]) -> Self {
        let [lo, hi] = bounding_box(nodes);
        let mean_area = areas.iter().sum::<f64>() / areas.len() as f64;
        let span = (hi[0] - lo[0]).max(hi[1] - lo[1]).max(1e-12);
        let cell = (2.0 * mean_area).sqrt().max(span / 2048.0);
        let nx = (((hi[0] - lo[0]) / cell).floor() as usize + 1).max(1);
        let ny = (((hi[1] - lo[1]) / cell).floor() as usize + 1).max(1);
        let mut grid = Grid {
            origin: lo,
            cell,
            nx,
            ny,
            start: vec![0; nx * ny + 1],
            items: Vec::new(),
        };
        let ranges: Vec<_> = triangles
            .iter()
            .map(|tri| {
                let ps = tri.map(|v| nodes[v]);
                let min = [
                    ps.iter().map(|p| p[0]).fold(f64::INFINITY, f64::min),
                    ps.iter().map(|p| p[1]).fold(f64::INFINITY, f64::min),
                ];
                let max = [
                    ps.iter().map(|p| p[0]).fold(f64::NEG_INFINITY, f64::max),
                    ps.iter().map(|p| p[1]).fold(f64::NEG_INFINITY, f64::max),
                ];
                (grid.cell_of(min), grid.cell_of(max))
            })
            .collect();
        let mut counts = vec![0usize; nx * ny];
        for &((i0, j0), (i1, j1)) in &ranges {
            for j in j0..=j1 {
                for i in i0..=i1 {
                    counts[j * nx + i] += 1;
                }
            }
        }
        for (c, &count) in counts.iter().enumerate() {
            grid.start[c + 1] = grid.start[c] + count;
        }
        let mut fill = grid.start.clone();
        grid.items = vec![0; grid.start[nx * ny]];
        for (t, &((i0, j0), (i1, j1))) in ranges.iter().enumerate() {
            for j in j0..=j1 {
                for i in i0..=i1 {
                    grid.items[fill[j * nx + i]] = t;
                    fill[j * nx + i] += 1;
                }
            }
        }
        grid
    }

    fn cell_of(&self, p: Vec2) -> (usize, usize) {
        let f = |x: f64, o: f64, n: usize| (((x - o) / self.cell).floor().max(0.0) as usize).min(n - 1);
        (f(p[0], self.origin[0], self.nx), f(p[1], self.origin[1], self.ny))
    }

    fn items_at(&self, i: usize, j: usize) -> &[usize] {
        let c = j * self.nx + i;
        &self.items[self.start[c]..self.start[c + 1]]
    }

    fn cell_items(&self, p: Vec2) -> Option<&[usize]> {
        let eps = 1e-9 * self.cell;
        let inside = |x: f64, o: f64, n: usize| x >= o - eps && x <= o + n as f64 * self.cell + eps;
        if !inside(p[0], self.origin[0], self.nx) || !inside(p[1], self.origin[1], self.ny) {
            return None;
        }
        let (i, j) = self.cell_of(p);
        Some(self.items_at(i, j))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn meshes_a_rectangle_with_good_triangles() {
        let poly = [[0.0, 0.0], [10.0, 0.0], [10.0, 8.0], [0.0, 8.0]];
        let mesh = Mesh::from_polygon(&poly, 1.0).unwrap();
        let total: f64 = mesh.areas.iter().sum();
        assert!((total - 80.0).abs() < 1e-9, "area {total}");
        assert!(
            mesh.nodes.len() > 80 && mesh.nodes.len() < 300,
            "{} nodes",
            mesh.nodes.len()
        );
        for tri in &mesh.triangles {
            let p = tri.map(|v| mesh.nodes[v]);
            for k in 0..3 {
                let (a, b, c) = (p[k], p[(k + 1) % 3], p[(k + 2) % 3]);
                let u = [b[0] - a[0], b[1] - a[1]];
                let v = [c[0] - a[0], c[1] - a[1]];
                let cos = (u[0] * v[0] + u[1] * v[1]) / ((u[0].hypot(u[1])) * v[0].hypot(v[1]));
                assert!(cos.acos().to_degrees() > 29.0);
            }
        }
    }

    #[test]
    fn meshes_a_non_convex_polygon() {
        let poly = [[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [5.0, 4.0], [0.0, 10.0]];
        let mesh = Mesh::from_polygon(&poly, 0.7).unwrap();
        let total: f64 = mesh.areas.iter().sum();
        let exact = 0.5 * 10.0 * 10.0 + 0.5 * 10.0 * 4.0;
        assert!((total - exact).abs() < 1e-9, "area {total} vs {exact}");
        assert!(mesh.locate([5.0, 6.0]).is_none(), "the notch is outside");
        assert!(mesh.locate([5.0, 2.0]).is_some());
    }

    #[test]
    fn locates_points_and_interpolates_linear_fields_exactly() {
        let poly = [[0.0, 0.0], [4.0, 0.0], [4.0, 3.0], [0.0, 3.0]];
        let mesh = Mesh::from_polygon(&poly, 0.5).unwrap();
        for p in [[0.0, 0.0], [4.0, 3.0], [1.234, 2.5], [3.9999, 0.0001], [2.0, 3.0]] {
            let (t, w) = mesh.locate(p).expect("inside");
            let f = |q: Vec2| 2.0 * q[0] - 3.0 * q[1] + 1.0;
            let tri = mesh.triangles[t];
            let v: f64 = (0..3).map(|k| w[k] * f(mesh.nodes[tri[k]])).sum();
            assert!((v - f(p)).abs() < 1e-9);
        }
        assert!(mesh.locate([4.1, 1.0]).is_none());
        assert!(mesh.locate([-0.1, 1.0]).is_none());
    }

    #[test]
    fn nearest_point_of_the_mesh_is_the_projection_onto_the_boundary() {
        let poly = [[0.0, 0.0], [4.0, 0.0], [4.0, 3.0], [0.0, 3.0]];
        let mesh = Mesh::from_polygon(&poly, 0.5).unwrap();
        let f = |q: Vec2| 2.0 * q[0] - 3.0 * q[1] + 1.0;
        // Outside points, their projections onto the square, and an inside point (itself).
        for (p, q) in [
            ([-0.3, 1.2], [0.0, 1.2]),
            ([4.5, -1.0], [4.0, 0.0]),
            ([2.2, 3.01], [2.2, 3.0]),
            ([-7.0, 1.5], [0.0, 1.5]),
            ([1.5, 1.5], [1.5, 1.5]),
        ] {
            let (t, w) = mesh.nearest(p);
            let tri = mesh.triangles[t];
            let v: f64 = (0..3).map(|k| w[k] * f(mesh.nodes[tri[k]])).sum();
            assert!((v - f(q)).abs() < 1e-9, "{p:?}: {v} vs {}", f(q));
        }
    }

    #[test]
    fn rejects_polygons_spade_cannot_take() {
        assert!(Mesh::from_polygon(&[[0.0, 0.0], [1.0, 1.0], [1.0, 0.0], [0.0, 1.0]], 0.3).is_err());
        assert!(Mesh::from_polygon(&[[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]], 0.3).is_err());
        assert!(Mesh::from_polygon(&[[0.0, 0.0], [1.0, 0.0]], 0.3).is_err());
        assert!(Mesh::from_polygon(&[[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]], f64::NAN).is_err());
    }

    #[test]
    fn rejects_bad_meshes() {
        let nodes = vec![[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]];
        assert!(Mesh::new(nodes.clone(), vec![[0, 2, 1]]).is_err());
        assert!(Mesh::new(nodes.clone(), vec![[0, 1, 3]]).is_err());
        assert!(Mesh::new(nodes.clone(), vec![]).is_err());
        assert!(Mesh::new(vec![[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]], vec![[0, 1, 2]]).is_err());
        assert!(Mesh::new(nodes.clone(), vec![[0, 1, 2]]).is_ok());
        let mut extra = nodes;
        extra.push([5.0, 5.0]);
        assert!(
            Mesh::new(extra, vec![[0, 1, 2]]).is_err(),
            "a node in no triangle"
        );
    }

    fn field_and_message(e: crate::CoreError) -> (String, String) {
        match e {
            crate::CoreError::InvalidInput { field, message } => (field, message),
            other => panic!("expected invalid input, got {other:?}"),
        }
    }

    #[test]
    fn rejects_duplicate_triangles_and_meshes_beyond_the_limits() {
        let nodes = vec![[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]];
        let (f, m) =
            field_and_message(Mesh::new(nodes.clone(), vec![[0, 1, 2], [0, 2, 3], [2, 0, 1]]).unwrap_err());
        assert_eq!(
            (f.as_str(), m.as_str()),
            ("triangles", "triangle 2 repeats triangle 0")
        );
        let (f, _) =
            field_and_message(Mesh::new(vec![[0.0, 0.0]; MAX_NODES + 1], vec![[0, 1, 2]]).unwrap_err());
        assert_eq!(f, "nodes");
        let (f, _) = field_and_message(Mesh::new(nodes, vec![[0, 1, 2]; MAX_TRIANGLES + 1]).unwrap_err());
        assert_eq!(f, "triangles");
        // 100 x 80 mm at 0.05 mm: ~6e6 nodes, refused from the estimate before anything is built.
        let (f, m) = field_and_message(
            Mesh::from_polygon(&[[0.0, 0.0], [100.0, 0.0], [100.0, 80.0], [0.0, 80.0]], 0.05).unwrap_err(),
        );
        assert!(f == "element_size" && m.starts_with("too small"), "{f}: {m}");
    }

    #[test]
    fn polygon_messages_say_what_is_wrong() {
        let (_, m) = field_and_message(
            Mesh::from_polygon(&[[0.0, 0.0], [1.0, 1.0], [1.0, 0.0], [0.0, 1.0]], 0.3).unwrap_err(),
        );
        assert!(m.starts_with("is self-intersecting"), "{m}");
        let (_, m) = field_and_message(
            Mesh::from_polygon(&[[0.0, 0.0], [10.0, 1e-269], [10.0, 10.0], [0.0, 10.0]], 1.0).unwrap_err(),
        );
        assert!(m.contains("round it to 0"), "{m}");
        let (_, m) = field_and_message(
            Mesh::from_polygon(&[[0.0, 0.0], [1e300, 0.0], [0.0, 1e300]], 1e299).unwrap_err(),
        );
        assert!(m.contains("beyond the limit"), "{m}");
    }
}
