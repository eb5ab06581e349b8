//! The 3-D bevel tip (model §14): a tip frame R in SO(3) whose third column is the tangent τ and
//! whose first two span the normal plane, and the material circular arc a curvature vector in that
//! plane cuts, the frame parallel-transported along it.

use crate::tet::Vec3;
use nalgebra::{Matrix3, Rotation3, Vector3};

/// A tip frame: columns R e1, R e2 (the normal plane, R e1 the bevel direction) and τ = R e3.
pub type Frame = Matrix3<f64>;

/// sin(x)/x, accurate near 0.
fn sinc(x: f64) -> f64 {
    if x.abs() < 1e-4 {
        1.0 - x * x / 6.0 + x.powi(4) / 120.0
    } else {
        x.sin() / x
    }
}

pub(crate) fn v3(p: Vec3) -> Vector3<f64> {
    Vector3::new(p[0], p[1], p[2])
}

pub(crate) fn a3(v: &Vector3<f64>) -> Vec3 {
    [v.x, v.y, v.z]
}

/// The tangent τ = R e3.
pub fn tangent(r: &Frame) -> Vec3 {
    a3(&r.column(2).into_owned())
}

/// The curvature vector k = k1 R e1 + k2 R e2 (1/mm) of frame coordinates `k`.
pub fn curvature_vector(r: &Frame, k: [f64; 2]) -> Vector3<f64> {
    r.column(0) * k[0] + r.column(1) * k[1]
}

/// The end point and frame of the circular arc of length `length` (mm) leaving `p` with frame `r`
/// and curvature vector of frame coordinates `k` (1/mm): the arc turns τ towards k by |k|·length in
/// the plane of τ and k, and the frame rotates with it about the binormal τ × k (parallel
/// transport: no twist about τ).
///
/// Written as p + ℓ sinc(θ) τ + ℓ²/2 sinc²(θ/2) k with θ = |k| ℓ and the rotation exp([ℓ τ × k]),
/// which have no cancellation as |k| → 0 (finite differences pass through k = 0).
pub fn arc3(p: Vec3, r: &Frame, k: [f64; 2], length: f64) -> (Vec3, Frame) {
    let tau = r.column(2).into_owned();
    let kv = curvature_vector(r, k);
    let theta = kv.norm() * length;
    let s = 0.5 * sinc(0.5 * theta);
    let d = tau * (length * sinc(theta)) + kv * (2.0 * length * length * s * s);
    let turn = Rotation3::from_scaled_axis(tau.cross(&kv) * length);
    ([p[0] + d.x, p[1] + d.y, p[2] + d.z], turn.matrix() * r)
}

/// Whether `r` is a rotation to `tol`: RᵀR = I and det R = +1.
pub fn is_rotation(r: &Frame, tol: f64) -> bool {
    (r.transpose() * r - Matrix3::identity()).abs().max() <= tol && (r.determinant() - 1.0).abs() <= tol
}

/// The rotation vector ξ with R = R* exp([ξ]×) (model §14's reduced frame coordinate).
pub fn frame_deviation(nominal: &Frame, r: &Frame) -> Vec3 {
    let rel = Rotation3::from_matrix_unchecked(nominal.transpose() * r);
    a3(&rel.scaled_axis())
}

/// R* exp([ξ]×).
pub fn frame_with_deviation(nominal: &Frame, xi: Vec3) -> Frame {
    nominal * Rotation3::from_scaled_axis(v3(xi)).matrix()
}

/// The frame whose tangent is `direction` and whose bevel direction is the component of `bevel`
/// normal to it; `None` when either is zero or they are parallel.
pub fn frame_from(direction: Vec3, bevel: Vec3) -> Option<Frame> {
    let t = v3(direction);
    let tn = t.norm();
    if tn <= 0.0 || !tn.is_finite() {
        return None;
    }
    let t = t / tn;
    let b = v3(bevel);
    let e1 = b - t * t.dot(&b);
    let n1 = e1.norm();
    if n1 <= 1e-12 * b.norm() || !n1.is_finite() {
        return None;
    }
    let e1 = e1 / n1;
    let e2 = t.cross(&e1);
    Some(Matrix3::from_columns(&[e1, e2, t]))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn planar(theta: f64) -> Frame {
        // e3 = (cos θ, sin θ, 0), e1 its left normal, e2 = +z: the 2-D needle's frame.
        frame_from([theta.cos(), theta.sin(), 0.0], [-theta.sin(), theta.cos(), 0.0]).unwrap()
    }

    #[test]
    fn a_planar_arc_is_the_2d_arc() {
        let (theta, kappa, len) = (0.3, 1.0 / 60.0, 20.0);
        let (p, r) = arc3([1.0, 2.0, 0.5], &planar(theta), [kappa, 0.0], len);
        let (q, th) = crate::needle::arc([1.0, 2.0], theta, kappa, len);
        assert!((p[0] - q[0]).abs() < 1e-13 && (p[1] - q[1]).abs() < 1e-13);
        assert!((p[2] - 0.5).abs() < 1e-15);
        assert!((r - planar(th)).abs().max() < 1e-14);
        assert!(is_rotation(&r, 1e-14));
    }

    #[test]
    fn an_arc_lies_on_its_circle_and_its_straight_limit_is_a_line() {
        let r0 = frame_from([0.2, -0.4, 0.9], [1.0, 0.3, 0.0]).unwrap();
        let k = [0.01, -0.02];
        let kv = curvature_vector(&r0, k);
        let radius = 1.0 / kv.norm();
        let centre = v3([1.0, 2.0, 3.0]) + kv / kv.norm_squared();
        for len in [1.0, 10.0, 50.0, 200.0] {
            let (p, r) = arc3([1.0, 2.0, 3.0], &r0, k, len);
            let d = v3(p) - centre;
            assert!((d.norm() - radius).abs() < 1e-10, "{} vs {radius}", d.norm());
            // In the plane of τ and k through the start.
            let normal = r0.column(2).cross(&kv);
            assert!((v3(p) - v3([1.0, 2.0, 3.0])).dot(&normal).abs() < 1e-12);
            // The tangent stays normal to the radius: τ ⟂ (p − centre).
            assert!(r.column(2).dot(&d).abs() < 1e-10);
            assert!(is_rotation(&r, 1e-13));
        }
        let (q, _) = arc3([0.0; 3], &r0, [0.0, 0.0], 5.0);
        let t = r0.column(2) * 5.0;
        assert!((v3(q) - t).norm() < 1e-14);
    }

    #[test]
    fn deviations_round_trip() {
        let r0 = frame_from([0.2, -0.4, 0.9], [1.0, 0.3, 0.0]).unwrap();
        let xi = [0.01, -0.03, 0.02];
        let r = frame_with_deviation(&r0, xi);
        let back = frame_deviation(&r0, &r);
        assert!((0..3).all(|i| (back[i] - xi[i]).abs() < 1e-14));
        assert!(frame_from([0.0, 0.0, 1.0], [0.0, 0.0, 2.0]).is_none());
        assert!(frame_from([0.0; 3], [1.0, 0.0, 0.0]).is_none());
    }
}
