//! Local convexification of the free space around a Gaussian tip position (model §7 step 1;
//! Patil, van den Berg, Alterovitz, ICRA 2012, §IV-B), and its coverage of a cut segment.
//!
//! Given static obstacle polygons and the tissue outline (the region *outside* the tissue is an
//! obstacle too) in the tissue frame, mm, and a tip position p ~ N(c, Σ), Σ = L Lᵀ (Cholesky):
//!
//! 1. whiten: z = L⁻¹(p − c), so the distribution is N(0, I) and distances are in standard
//!    deviations;
//! 2. take the closest remaining obstacle point z₀ to the origin (parry's point projection on the
//!    boundary segments); the half-plane through z₀ normal to z₀, nᵀz ≤ d with n = z₀/|z₀| and
//!    d = |z₀|, keeps the origin's side;
//! 3. prune: clip every boundary segment to the part strictly in front of that half-plane (what is
//!    behind it is already excluded);
//! 4. repeat while the closest remaining point is within `max_sigma` standard deviations;
//! 5. map back: nᵀL⁻¹(p − c) ≤ d is aᵀp ≤ b with a ∝ L⁻ᵀn, scaled to a unit vector, and
//!    b = aᵀc + d/|L⁻ᵀn|. The standardized distance (b − aᵀc)/√(aᵀΣa) is d.
//!
//! A mean inside an obstacle (or outside the tissue) gives that obstacle's constraint first: the
//! half-plane through the nearest boundary point z₀ with its normal pointing into the obstacle,
//! n = −z₀/|z₀|, d = −|z₀| < 0, so Φ(d) < ½ and the truncation moves the mean out through z₀.
//!
//! Segment coverage (model §7 step 1): the simulator flags a collision anywhere on the straight
//! cut between the tips of stages t−1 and t, and an exit when the stage-t tip is outside the
//! tissue. The deviation x̄ = p − p* of the tip is taken to be the same all along the cut (the cut
//! is rigidly shifted by x̄_t). [`Geometry::segment_constraints`] covers the cut in one of two ways:
//!
//! * **Swept** (the default): the part s ∈ [s₀, 1] of the cut p*_t − (1 − s) c, c = p*_t − p*_{t−1},
//!   shifted by x̄_t meets obstacle O exactly when the stage-t tip p_t = p*_t + x̄_t lies in
//!   O ⊕ [0, r], r = (1 − s₀) c, the obstacle swept forward along the cut. Its boundary lies on the
//!   edges of O, of O + r and the vertices' sweeps v + [0, r], all inside it, so the closest of
//!   those pieces is the closest point of the swept region: one convexification at the stage-t tip
//!   (mean p*_t + m), the obstacles swept and the tissue not, gives the constraints on p_t, i.e.
//!   aᵀx̄_t ≤ b − aᵀp*_t. A piece's point records the fraction s of the cut it came from (1 on O,
//!   s₀ on O + r). s₀ = 1/n, n = `points_per_segment`: the span the points rule covers, the cut's
//!   start left to the previous stage, whose end it is. Swept from s₀ = 0 the stage counted the
//!   previous stage's contact again and the estimate fell 1.7 points below its own linear loop on
//!   the default scene's candidates (from 1/4: 0.6). The price: an obstacle corner within the first
//!   1/n of a cut, past the previous tip, is seen by neither stage (both rules; on a toy with 10 mm
//!   stages a corner 1.25 mm past the start left the estimate 9.5 points above Monte Carlo; needle
//!   stages are at most `insertion_max`, 3 mm in the shipped scenes). When the mean-shifted cut
//!   itself crosses an obstacle, the region contains the mean and its exit direction needs the true
//!   boundary, which the pieces over-cover: that stage is covered by points.
//! * **Points** (the points rule of model §7): the convexification at the points p*_k = p*_{t−1} + s_k c,
//!   s_k = k/n, k = 1 … n (the end included, the start — the previous stage's end, already
//!   constrained there — not), each shifted by m, with the obstacles only, and at the end point alone
//!   for the tissue; per obstacle the half-plane with the smallest standardized distance over the
//!   points, and all the tissue half-planes of the end point. A half-plane aᵀp ≤ b found at p*_k
//!   constrains the stage-t deviation as aᵀ(p*_k + x̄_t) ≤ b, i.e. aᵀx̄_t ≤ b − aᵀp*_k; its
//!   standardized distance under x̄_t ~ N(m, Σ) is the one found at p*_k. One half-plane at the
//!   nearest point misses the cut sweeping past a corner: on `suite-angled`, where plans pass
//!   under a vessel's corner, it put one stage's collision probability at 0.36 where the shifted
//!   cut's is 0.45 (the estimate 3.8 points above its linear loop over 4 plans; swept 0.6).

use crate::collision::Polygon;
use crate::error::{check_finite, invalid, Result};
use crate::mesh::Vec2;
use parry2d_f64::math::Vector2;
use parry2d_f64::query::PointQuery;
use parry2d_f64::shape::Segment;

/// Default number of standard deviations beyond which geometry is ignored (model §7: ~3.5σ).
pub const DEFAULT_MAX_SIGMA: f64 = 3.5;
/// Default number of points per cut segment (model §7: four gave 0.604 against MC 0.598).
pub const DEFAULT_POINTS_PER_SEGMENT: usize = 4;
/// Upper bound on the half-planes of one convexification (a safeguard for very ragged polygons).
const MAX_HALF_PLANES: usize = 64;
/// Geometry closer than this to a new half-plane (in σ, relative to max(1, |d|)) counts as behind it.
const PRUNE_TOL: f64 = 1e-9;

/// Which region a half-plane keeps the tip out of.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Source {
    /// Obstacle `i` of the geometry, in the order given.
    Obstacle(usize),
    /// The region outside the tissue outline.
    Tissue,
}

/// A half-plane aᵀp ≤ b in the tissue frame (a unit vector, b in mm) and its standardized
/// distance (b − aᵀc)/√(aᵀΣa) from the mean c of the distribution it was built for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HalfPlane {
    pub source: Source,
    /// Unit outward normal a (pointing into the excluded region).
    pub normal: Vec2,
    /// Offset b, mm.
    pub offset: f64,
    /// Standardized distance α, in standard deviations; negative when the mean is excluded.
    pub sigmas: f64,
}

/// A constraint aᵀx̄ ≤ b on the stage-t tip-position deviation x̄ = p − p*_t, built at (swept: for)
/// the point of the cut at fraction `fraction` of the way from p*_{t−1} to p*_t (module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SegmentConstraint {
    pub source: Source,
    /// Unit normal a.
    pub normal: Vec2,
    /// Offset b on the deviation, mm.
    pub offset: f64,
    /// Standardized distance (b − aᵀm)/√(aᵀΣa) under x̄ ~ N(m, Σ).
    pub sigmas: f64,
    /// s ∈ [0, 1] of the cut point that gave this constraint.
    pub fraction: f64,
}

/// Options of the convexification.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ConvexifyOptions {
    /// Geometry farther than this many standard deviations is ignored; > 0.
    pub max_sigma: f64,
    /// Points per cut segment, ≥ 1 (the end point included): the points rule, and the swept rule's
    /// stages whose mean-shifted cut crosses an obstacle.
    pub points_per_segment: usize,
    /// The obstacles swept along the cut (module docs) instead of convexified at points.
    pub sweep: bool,
}

impl Default for ConvexifyOptions {
    fn default() -> Self {
        Self {
            max_sigma: DEFAULT_MAX_SIGMA,
            points_per_segment: DEFAULT_POINTS_PER_SEGMENT,
            sweep: true,
        }
    }
}

impl ConvexifyOptions {
    fn check(&self) -> Result<()> {
        if !(self.max_sigma.is_finite() && self.max_sigma > 0.0) {
            return Err(invalid(
                "max_sigma",
                format!("must be a positive number (got {})", self.max_sigma),
            ));
        }
        if self.points_per_segment == 0 {
            return Err(invalid("points_per_segment", "must be >= 1"));
        }
        Ok(())
    }
}

/// The lower Cholesky factor of a 2×2 covariance, with the whitening map and its transpose.
#[derive(Debug, Clone, Copy)]
struct Whitening {
    l11: f64,
    l21: f64,
    l22: f64,
}

impl Whitening {
    fn new(cov: &[[f64; 2]; 2]) -> Result<Self> {
        check_finite("cov", &[cov[0][0], cov[0][1], cov[1][0], cov[1][1]])?;
        let scale = cov[0][0].abs().max(cov[1][1].abs()).max(f64::MIN_POSITIVE);
        if (cov[0][1] - cov[1][0]).abs() > 1e-9 * scale {
            return Err(invalid("cov", "not symmetric"));
        }
        let s21 = 0.5 * (cov[0][1] + cov[1][0]);
        if cov[0][0] <= 0.0 {
            return Err(invalid("cov", "not positive definite"));
        }
        let l11 = cov[0][0].sqrt();
        let l21 = s21 / l11;
        let r = cov[1][1] - l21 * l21;
        if r <= 1e-14 * scale {
            return Err(invalid("cov", "not positive definite"));
        }
        Ok(Self {
            l11,
            l21,
            l22: r.sqrt(),
        })
    }

    /// z = L⁻¹ w.
    fn whiten(&self, w: Vector2) -> Vector2 {
        let z1 = w.x / self.l11;
        Vector2::new(z1, (w.y - self.l21 * z1) / self.l22)
    }

    /// L⁻ᵀ n: the tissue-frame normal of the whitened normal n.
    fn unwhiten_normal(&self, n: Vector2) -> Vector2 {
        let a2 = n.y / self.l22;
        Vector2::new((n.x - self.l21 * a2) / self.l11, a2)
    }
}

/// One boundary polygon in the tissue frame: its vertices (for point location) and its source.
#[derive(Debug, Clone)]
struct Boundary {
    source: Source,
    polygon: Polygon,
    vertices: Vec<Vector2>,
}

/// A boundary segment in whitened coordinates with the cut fraction s at each of its ends (1: the
/// stage-t tip itself; the swept rule's pieces of O + r are s₀).
#[derive(Debug, Clone, Copy)]
struct Piece {
    source: Source,
    segment: Segment,
    fraction: [f64; 2],
}

/// The static geometry the tip must avoid: obstacle polygons and, optionally, the tissue outline.
#[derive(Debug, Clone)]
pub struct Geometry {
    boundaries: Vec<Boundary>,
    n_obstacles: usize,
}

impl Geometry {
    /// `obstacles`: simple polygons (either orientation, ≥ 3 vertices, closing vertex not
    /// repeated); `tissue`: the tissue outline, whose outside is excluded, or None.
    pub fn new(obstacles: &[Vec<Vec2>], tissue: Option<&[Vec2]>) -> Result<Self> {
        let mut boundaries = Vec::with_capacity(obstacles.len() + 1);
        for (i, poly) in obstacles.iter().enumerate() {
            boundaries.push(Self::boundary(
                &format!("obstacles[{i}]"),
                Source::Obstacle(i),
                poly,
            )?);
        }
        if let Some(poly) = tissue {
            boundaries.push(Self::boundary("tissue", Source::Tissue, poly)?);
        }
        Ok(Self {
            boundaries,
            n_obstacles: obstacles.len(),
        })
    }

    fn boundary(field: &str, source: Source, poly: &[Vec2]) -> Result<Boundary> {
        if poly.len() < 3 {
            return Err(invalid(
                field,
                format!("a polygon needs at least 3 vertices (got {})", poly.len()),
            ));
        }
        check_finite(field, &poly.iter().flatten().copied().collect::<Vec<_>>())?;
        Ok(Boundary {
            source,
            polygon: Polygon::new(poly),
            vertices: poly.iter().map(|p| Vector2::new(p[0], p[1])).collect(),
        })
    }

    pub fn n_obstacles(&self) -> usize {
        self.n_obstacles
    }

    /// Local convexification around p ~ N(mean, cov): the half-planes in the order found (the
    /// inside-obstacle ones first). `include_tissue` chooses whether the tissue outline takes part.
    pub fn convexify(
        &self,
        mean: Vec2,
        cov: &[[f64; 2]; 2],
        max_sigma: f64,
        include_tissue: bool,
    ) -> Result<Vec<HalfPlane>> {
        check_finite("mean", &mean)?;
        ConvexifyOptions {
            max_sigma,
            points_per_segment: 1,
            sweep: false,
        }
        .check()?;
        let w = Whitening::new(cov)?;
        let mut pieces = Vec::new();
        let mut out = Vec::new();
        self.convexify_into(mean, &w, max_sigma, include_tissue, None, &mut pieces, &mut out);
        Ok(out.into_iter().map(|(h, _)| h).collect())
    }

    /// The constraints on the stage-t tip deviation covering the cut from `start` = p*_{t−1} to
    /// `end` = p*_t, for x̄_t ~ N(`deviation_mean`, `cov`), by the swept or the points rule (module
    /// docs), plus the tissue half-planes at the end point.
    pub fn segment_constraints(
        &self,
        start: Vec2,
        end: Vec2,
        deviation_mean: Vec2,
        cov: &[[f64; 2]; 2],
        options: &ConvexifyOptions,
    ) -> Result<Vec<SegmentConstraint>> {
        check_finite("start", &start)?;
        check_finite("end", &end)?;
        check_finite("deviation_mean", &deviation_mean)?;
        options.check()?;
        let w = Whitening::new(cov)?;
        if options.sweep {
            if let Some(out) = self.swept_constraints(
                start,
                end,
                deviation_mean,
                &w,
                options.max_sigma,
                options.points_per_segment,
            ) {
                return Ok(out);
            }
        }
        Ok(self.point_constraints(start, end, deviation_mean, &w, options))
    }

    /// The swept rule, or None when the mean-shifted cut crosses an obstacle (module docs).
    fn swept_constraints(
        &self,
        start: Vec2,
        end: Vec2,
        m: Vec2,
        w: &Whitening,
        max_sigma: f64,
        points: usize,
    ) -> Option<Vec<SegmentConstraint>> {
        let s0 = 1.0 / points as f64;
        let reach = Vector2::new(end[0] - start[0], end[1] - start[1]) * (1.0 - s0);
        let centre = [end[0] + m[0], end[1] + m[1]];
        let tail = [centre[0] - reach.x, centre[1] - reach.y];
        if self
            .boundaries
            .iter()
            .any(|b| b.source != Source::Tissue && b.polygon.intersects_segment(tail, centre))
        {
            return None;
        }
        let mut pieces = Vec::new();
        let mut planes = Vec::new();
        self.convexify_into(
            centre,
            w,
            max_sigma,
            true,
            Some((reach, s0)),
            &mut pieces,
            &mut planes,
        );
        let on_tip = |h: &HalfPlane| h.offset - (h.normal[0] * end[0] + h.normal[1] * end[1]);
        Some(
            planes
                .iter()
                .map(|(h, s)| SegmentConstraint {
                    source: h.source,
                    normal: h.normal,
                    offset: on_tip(h),
                    sigmas: h.sigmas,
                    fraction: *s,
                })
                .collect(),
        )
    }

    /// The points rule (module docs).
    fn point_constraints(
        &self,
        start: Vec2,
        end: Vec2,
        deviation_mean: Vec2,
        w: &Whitening,
        options: &ConvexifyOptions,
    ) -> Vec<SegmentConstraint> {
        let n = options.points_per_segment;
        let mut best: Vec<Option<SegmentConstraint>> = vec![None; self.n_obstacles];
        let mut tissue = Vec::new();
        let mut pieces = Vec::new();
        let mut planes = Vec::new();
        for k in 1..=n {
            let s = k as f64 / n as f64;
            let nominal = [
                start[0] + s * (end[0] - start[0]),
                start[1] + s * (end[1] - start[1]),
            ];
            let centre = [nominal[0] + deviation_mean[0], nominal[1] + deviation_mean[1]];
            planes.clear();
            self.convexify_into(
                centre,
                w,
                options.max_sigma,
                k == n,
                None,
                &mut pieces,
                &mut planes,
            );
            for (h, _) in &planes {
                // aᵀ(p*_k + x̄) ≤ b  ⇔  aᵀx̄ ≤ b − aᵀp*_k (the deviation is the same along the cut).
                let c = SegmentConstraint {
                    source: h.source,
                    normal: h.normal,
                    offset: h.offset - (h.normal[0] * nominal[0] + h.normal[1] * nominal[1]),
                    sigmas: h.sigmas,
                    fraction: s,
                };
                match h.source {
                    Source::Obstacle(i) => {
                        if best[i].is_none_or(|b| c.sigmas < b.sigmas) {
                            best[i] = Some(c);
                        }
                    }
                    Source::Tissue => tissue.push(c),
                }
            }
        }
        best.into_iter().flatten().chain(tissue).collect()
    }

    /// The convexification loop around `centre`, the obstacles swept along `sweep` = (r, s₀) when
    /// given (module docs); `pieces` is scratch space, half-planes and the cut fraction of the point
    /// that gave each are appended to `out`.
    #[allow(clippy::too_many_arguments)]
    fn convexify_into(
        &self,
        centre: Vec2,
        w: &Whitening,
        max_sigma: f64,
        include_tissue: bool,
        sweep: Option<(Vector2, f64)>,
        pieces: &mut Vec<Piece>,
        out: &mut Vec<(HalfPlane, f64)>,
    ) {
        let c = Vector2::new(centre[0], centre[1]);
        pieces.clear();
        let mut inside = Vec::new();
        for b in &self.boundaries {
            if b.source == Source::Tissue && !include_tissue {
                continue;
            }
            let n = b.vertices.len();
            let first = pieces.len();
            let piece = |p: Vector2, q: Vector2, fraction: [f64; 2]| Piece {
                source: b.source,
                segment: Segment::new(w.whiten(p - c), w.whiten(q - c)),
                fraction,
            };
            for i in 0..n {
                let (p, q) = (b.vertices[i], b.vertices[(i + 1) % n]);
                pieces.push(piece(p, q, [1.0, 1.0]));
                if let (Some((reach, s0)), Source::Obstacle(_)) = (sweep, b.source) {
                    pieces.push(piece(p + reach, q + reach, [s0, s0]));
                    pieces.push(piece(p, p + reach, [1.0, s0]));
                }
            }
            // The mean inside an obstacle, or outside the tissue, is in the excluded region (never
            // an obstacle for the swept rule: its caller falls back to points then).
            if (b.source == Source::Tissue) != b.polygon.contains(centre) {
                inside.push((b.source, first..pieces.len()));
            }
        }
        let before = out.len();
        // Excluded regions that contain the mean: normal into the region through the nearest
        // boundary point, d = −|z₀| (module docs).
        let inside: Vec<_> = inside
            .into_iter()
            .filter_map(|(source, range)| closest(&pieces[range]).map(|(_, z0, r, s)| (source, z0, r, s)))
            .collect();
        for (source, z0, r, s) in inside {
            if r <= 0.0 {
                continue; // the mean on the boundary itself: no direction; the loop below drops it
            }
            let n = -z0 / r;
            out.push((half_plane(w, c, source, n, -r), s));
            prune(pieces, n, -r);
        }
        while out.len() - before < MAX_HALF_PLANES {
            let Some((i, z0, r, s)) = closest(pieces) else {
                break;
            };
            if r > max_sigma {
                break;
            }
            if r <= 0.0 {
                // The mean on the boundary itself: no direction from z₀; drop that piece.
                pieces.swap_remove(i);
                continue;
            }
            let n = z0 / r;
            out.push((half_plane(w, c, pieces[i].source, n, r), s));
            prune(pieces, n, r);
        }
    }
}

/// The closest point to the origin over `pieces`: (index, point, distance, cut fraction there).
fn closest(pieces: &[Piece]) -> Option<(usize, Vector2, f64, f64)> {
    let mut best: Option<(usize, Vector2, f64)> = None;
    for (i, piece) in pieces.iter().enumerate() {
        let p = piece.segment.project_local_point(Vector2::ZERO, true).point;
        let d = p.length();
        if best.is_none_or(|b| d < b.2) {
            best = Some((i, p, d));
        }
    }
    best.map(|(i, p, d)| {
        let Piece {
            segment: seg,
            fraction: [fa, fb],
            ..
        } = pieces[i];
        let along = seg.b - seg.a;
        let tau = if along.length_squared() > 0.0 {
            ((p - seg.a).dot(along) / along.length_squared()).clamp(0.0, 1.0)
        } else {
            0.0
        };
        (i, p, d, fa + tau * (fb - fa))
    })
}

/// Maps nᵀL⁻¹(p − c) ≤ d back to a unit-normal half-plane aᵀp ≤ b (module docs, step 5).
fn half_plane(w: &Whitening, c: Vector2, source: Source, n: Vector2, d: f64) -> HalfPlane {
    let a = w.unwhiten_normal(n);
    let len = a.length();
    let a = a / len;
    HalfPlane {
        source,
        normal: [a.x, a.y],
        offset: a.dot(c) + d / len,
        sigmas: d,
    }
}

/// Clips every piece to its part strictly in front of nᵀz = d (nᵀz < d), dropping the rest; the
/// cut fraction is interpolated with the clip.
fn prune(pieces: &mut Vec<Piece>, n: Vector2, d: f64) {
    let limit = d - PRUNE_TOL * d.abs().max(1.0);
    pieces.retain_mut(
        |Piece {
             segment: seg,
             fraction: f,
             ..
         }| {
            let (fa, fb) = (n.dot(seg.a) - limit, n.dot(seg.b) - limit);
            match (fa < 0.0, fb < 0.0) {
                (true, true) => true,
                (false, false) => false,
                (true, false) => {
                    let tau = fa / (fa - fb);
                    seg.b = seg.a + (seg.b - seg.a) * tau;
                    f[1] = f[0] + (f[1] - f[0]) * tau;
                    true
                }
                (false, true) => {
                    let tau = fa / (fa - fb);
                    seg.a = seg.a + (seg.b - seg.a) * tau;
                    f[0] = f[0] + (f[1] - f[0]) * tau;
                    true
                }
            }
        },
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    fn square(x0: f64, y0: f64, s: f64) -> Vec<Vec2> {
        vec![[x0, y0], [x0 + s, y0], [x0 + s, y0 + s], [x0, y0 + s]]
    }

    const I: [[f64; 2]; 2] = [[1.0, 0.0], [0.0, 1.0]];

    #[test]
    fn nearest_face_of_a_square_for_an_isotropic_gaussian() {
        let g = Geometry::new(&[square(2.0, -1.0, 2.0)], None).unwrap();
        let h = g.convexify([0.0, 0.0], &I, 3.5, true).unwrap();
        assert_eq!(h.len(), 1);
        assert!((h[0].normal[0] - 1.0).abs() < 1e-12 && h[0].normal[1].abs() < 1e-12);
        assert!((h[0].offset - 2.0).abs() < 1e-12 && (h[0].sigmas - 2.0).abs() < 1e-12);
        assert_eq!(h[0].source, Source::Obstacle(0));
    }

    #[test]
    fn mean_inside_an_obstacle_is_excluded() {
        let g = Geometry::new(&[square(-1.0, -0.5, 3.0)], None).unwrap();
        let h = g.convexify([0.0, 0.0], &I, 3.5, true).unwrap();
        // Nearest face y = −0.5: keep y ≤ −0.5, i.e. normal (0, 1), b = −0.5.
        assert!((h[0].normal[1] - 1.0).abs() < 1e-12 && (h[0].offset + 0.5).abs() < 1e-12);
        assert!(h[0].sigmas < 0.0);
    }

    #[test]
    fn shifted_constraint_keeps_its_standardized_distance() {
        let g = Geometry::new(&[square(4.0, 1.0, 1.0)], None).unwrap();
        let cov = [[0.5, 0.1], [0.1, 0.3]];
        let m = [0.1, -0.2];
        let out = g
            .segment_constraints([0.0, 0.0], [10.0, 0.0], m, &cov, &ConvexifyOptions::default())
            .unwrap();
        assert_eq!(out.len(), 1);
        let c = out[0];
        let s = (c.normal[0] * (cov[0][0] * c.normal[0] + cov[0][1] * c.normal[1])
            + c.normal[1] * (cov[1][0] * c.normal[0] + cov[1][1] * c.normal[1]))
            .sqrt();
        let alpha = (c.offset - c.normal[0] * m[0] - c.normal[1] * m[1]) / s;
        assert!((alpha - c.sigmas).abs() < 1e-10, "{alpha} vs {}", c.sigmas);
    }

    /// min over the obstacle's vertices v and the ends p of a cut span of aᵀ(v − p) − b: ≥ 0 when
    /// every deviation that makes the shifted span meet the (convex) obstacle violates aᵀx̄ ≤ b.
    fn cover_margin(c: &SegmentConstraint, obstacle: &[Vec2], start: Vec2, end: Vec2) -> f64 {
        let mut worst = f64::INFINITY;
        for v in obstacle {
            for p in [start, end] {
                worst = worst.min(c.normal[0] * (v[0] - p[0]) + c.normal[1] * (v[1] - p[1]) - c.offset);
            }
        }
        worst
    }

    #[test]
    fn the_swept_rule_covers_a_cut_passing_a_corner_and_the_points_rule_does_not() {
        let obstacle = square(2.0, 1.0, 1.0);
        let g = Geometry::new(std::slice::from_ref(&obstacle), None).unwrap();
        let (start, end, cov) = ([0.0, 0.0], [3.5, 0.6], [[0.25, 0.0], [0.0, 0.25]]);
        let swept = g
            .segment_constraints(start, end, [0.0, 0.0], &cov, &ConvexifyOptions::default())
            .unwrap();
        let points = g
            .segment_constraints(
                start,
                end,
                [0.0, 0.0],
                &cov,
                &ConvexifyOptions {
                    sweep: false,
                    ..Default::default()
                },
            )
            .unwrap();
        assert_eq!((swept.len(), points.len()), (1, 1));
        // The span both rules cover: s ∈ [1/4, 1].
        let first = [
            start[0] + 0.25 * (end[0] - start[0]),
            start[1] + 0.25 * (end[1] - start[1]),
        ];
        // Swept: the region's supporting line, touching it (margin 0) and excluding all of it.
        assert!(
            cover_margin(&swept[0], &obstacle, first, end).abs() < 1e-12,
            "{swept:?}"
        );
        // Points: the line through the corner seen from one point lets another part of the cut clip it.
        assert!(
            cover_margin(&points[0], &obstacle, first, end) < -0.1,
            "{points:?}"
        );
        assert!(swept[0].sigmas < points[0].sigmas);
        assert!((0.0..=1.0).contains(&swept[0].fraction));
    }

    #[test]
    fn a_cut_crossing_an_obstacle_at_the_mean_is_covered_by_points() {
        let g = Geometry::new(&[square(2.0, 1.0, 1.0)], None).unwrap();
        let (start, end, cov) = ([0.0, 0.0], [4.0, 1.5], [[0.25, 0.0], [0.0, 0.25]]);
        let swept = g
            .segment_constraints(start, end, [0.0, 0.0], &cov, &ConvexifyOptions::default())
            .unwrap();
        let points = g
            .segment_constraints(
                start,
                end,
                [0.0, 0.0],
                &cov,
                &ConvexifyOptions {
                    sweep: false,
                    ..Default::default()
                },
            )
            .unwrap();
        assert_eq!(swept, points);
    }

    #[test]
    fn bad_covariance_is_invalid_input() {
        let g = Geometry::new(&[square(4.0, 1.0, 1.0)], None).unwrap();
        let e = g
            .convexify([0.0, 0.0], &[[1.0, 2.0], [2.0, 1.0]], 3.5, true)
            .unwrap_err();
        assert!(e.to_string().starts_with("cov:"));
    }
}
