//! Kinematic bevel-tip needle: circular arcs of bounded curvature in the tissue frame.

use crate::mesh::Vec2;

/// sin(x)/x, accurate near 0.
fn sinc(x: f64) -> f64 {
    if x.abs() < 1e-4 {
        1.0 - x * x / 6.0 + x.powi(4) / 120.0
    } else {
        x.sin() / x
    }
}

/// The end point and heading of the circular arc of length `length` (mm) and curvature `kappa`
/// (1/mm, positive turns counter-clockwise) leaving `p` with heading `theta` (rad).
///
/// Written as chord = length · sinc(κℓ/2) along θ + κℓ/2, which has no cancellation as κ → 0
/// (finite differences in the curvature pass through κ = 0).
pub fn arc(p: Vec2, theta: f64, kappa: f64, length: f64) -> (Vec2, f64) {
    let turn = kappa * length;
    let chord = length * sinc(0.5 * turn);
    let mid = theta + 0.5 * turn;
    ([p[0] + chord * mid.cos(), p[1] + chord * mid.sin()], theta + turn)
}

/// Σ cut_i · |w_i − w_{i−1}| / |P_i − P_{i−1}| (model §4 step 2): the world length of a shaft
/// whose material points are `material` and world points `world`, each cut's material arc length
/// times the stretch of its chord, in 2-D or 3-D (`dist` the dimension's distance).
pub(crate) fn stretched_length<P>(
    material: &[P],
    cuts: &[f64],
    world: &[P],
    dist: impl Fn(&P, &P) -> f64,
) -> f64 {
    let mut len = 0.0;
    for i in 1..material.len() {
        let chord = dist(&material[i], &material[i - 1]);
        if chord > 0.0 {
            len += cuts[i - 1] * dist(&world[i], &world[i - 1]) / chord;
        }
    }
    len
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn arc_matches_the_circle_and_the_straight_limit() {
        let (p, th) = arc([1.0, 2.0], 0.3, 1.0 / 60.0, 20.0);
        // Centre of the circle: left of the heading at distance R.
        let r = 60.0;
        let c = [1.0 - r * 0.3f64.sin(), 2.0 + r * 0.3f64.cos()];
        assert!(((p[0] - c[0]).hypot(p[1] - c[1]) - r).abs() < 1e-12);
        assert!((th - (0.3 + 20.0 / 60.0)).abs() < 1e-15);
        let (q, _) = arc([0.0, 0.0], 0.0, 1e-12, 5.0);
        assert!((q[0] - 5.0).abs() < 1e-12 && q[1].abs() < 1e-10);
        let (q0, _) = arc([0.0, 0.0], 0.7, 0.0, 5.0);
        assert!((q0[0] - 5.0 * 0.7f64.cos()).abs() < 1e-14);
    }
}
