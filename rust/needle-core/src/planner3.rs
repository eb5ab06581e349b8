//! The planner's search in 3-D (model §9 with the tip of model §14): the 3-D simulator as a
//! [`SearchSpace`], so the one search of `planner` grows its trees.
//!
//! A tip at P with tangent τ reaches a sample q along a circular arc iff q lies in front of it and
//! the arc's curvature 2 sin α / |q − P| (α the angle between τ and q − P) is within the limit: the
//! curvature-bounded reachable cone. The arc lies in the plane of τ and q − P, so the steering
//! control points the curvature vector along the component of q − P normal to τ.

use crate::error::Result;
use crate::needle3::{v3, Frame};
use crate::params::Parameters3;
use crate::planner::{FoundPlan, Reach, Search, SearchSettings, SearchSpace};
use crate::sim3::Simulator3;
use crate::state3::State3;
use crate::surface::Target3;
use crate::tet::Vec3;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use std::f64::consts::PI;
use std::sync::Arc;

/// Distance from a tip at `tip` with frame `frame` to `sample`, and the curvature of the arc that
/// leaves the tip tangentially and passes through it, 2 sin α / d with α the angle between the
/// tangent and the sample's direction; a sample behind the tip (α >= π/2) gets infinite curvature.
pub fn reachability3(tip: Vec3, frame: &Frame, sample: Vec3) -> (f64, f64) {
    let w = v3(sample) - v3(tip);
    let d = w.norm();
    let tau = frame.column(2);
    let along = tau.dot(&w);
    let curvature = if along > 0.0 {
        2.0 * tau.cross(&w).norm() / (d * d).max(1e-24)
    } else {
        f64::INFINITY
    };
    (d, curvature)
}

/// The control (δ, c1, c2) of the arc from a tip with frame `frame` through a sample at
/// `distance` and bearing `offset` (the sample's direction less its component along the tangent,
/// world axes) with curvature `curvature`: the arc's length d·α/sin α, its curvature vector along
/// `offset` in frame coordinates, as a fraction of `max_curvature`.
pub fn steering3(frame: &Frame, offset: Vec3, distance: f64, curvature: f64, max_curvature: f64) -> [f64; 3] {
    let sin_alpha = (0.5 * curvature * distance).clamp(0.0, 1.0);
    let alpha = sin_alpha.asin();
    let arc = if alpha < 1e-9 {
        distance
    } else {
        distance * alpha / sin_alpha
    };
    let local = frame.transpose() * v3(offset);
    let n = local.x.hypot(local.y);
    let c = if n > 0.0 {
        curvature / max_curvature / n
    } else {
        0.0
    };
    [arc, c * local.x, c * local.y]
}

/// The 3-D simulator as a search space, expanding with full steps.
#[derive(Debug)]
pub struct VolumeSpace {
    sim: Arc<Simulator3>,
    nominal: Parameters3,
    bbox: [Vec3; 2],
    /// The target surface's box, sampled from by rejection (unused for a sphere).
    target_box: [Vec3; 2],
}

fn box_of(points: &[Vec3]) -> [Vec3; 2] {
    let mut b = [[f64::INFINITY; 3], [f64::NEG_INFINITY; 3]];
    for p in points {
        for k in 0..3 {
            b[0][k] = b[0][k].min(p[k]);
            b[1][k] = b[1][k].max(p[k]);
        }
    }
    b
}

fn uniform_in(rng: &mut ChaCha8Rng, [lo, hi]: [Vec3; 2]) -> Vec3 {
    [
        rng.random_range(lo[0]..=hi[0]),
        rng.random_range(lo[1]..=hi[1]),
        rng.random_range(lo[2]..=hi[2]),
    ]
}

impl VolumeSpace {
    pub fn new(sim: Arc<Simulator3>) -> Self {
        let target_box = match &sim.config().target {
            Target3::Sphere { .. } => [[0.0; 3]; 2],
            Target3::Surface(s) => box_of(&s.vertices()),
        };
        Self {
            nominal: sim.config().nominal,
            bbox: box_of(&sim.tissue().mesh().nodes),
            target_box,
            sim,
        }
    }

    pub fn simulator(&self) -> &Arc<Simulator3> {
        &self.sim
    }
}

impl SearchSpace for VolumeSpace {
    type State = State3;
    type Control = [f64; 3];
    type Point = Vec3;
    type Prepared = ();

    fn root(&self) -> State3 {
        self.sim.initial_state()
    }

    fn tip(&self, y: &State3) -> Vec3 {
        y.tip().pos
    }

    fn stage(&self, y: &State3) -> usize {
        y.stage
    }

    fn squared_distance(&self, p: Vec3, q: Vec3) -> f64 {
        (0..3).map(|k| (p[k] - q[k]).powi(2)).sum()
    }

    fn distance(&self, p: Vec3, q: Vec3) -> f64 {
        self.squared_distance(p, q).sqrt()
    }

    fn reachability(&self, y: &State3, sample: Vec3) -> (f64, f64) {
        reachability3(y.tip().pos, &y.frame, sample)
    }

    fn max_curvature(&self) -> f64 {
        self.sim.config().needle.max_curvature
    }

    /// Rejection from the mesh's bounding box.
    fn sample_tissue(&self, rng: &mut ChaCha8Rng) -> Vec3 {
        loop {
            let p = uniform_in(rng, self.bbox);
            if self.sim.material_point(p).inside() {
                return p;
            }
        }
    }

    /// Rejection from the sphere's cube or the surface's box.
    fn sample_target(&self, rng: &mut ChaCha8Rng) -> Vec3 {
        match &self.sim.config().target {
            Target3::Sphere { center, radius } => {
                let b = [center.map(|c| c - radius), center.map(|c| c + radius)];
                loop {
                    let p = uniform_in(rng, b);
                    if (0..3).map(|k| (p[k] - center[k]).powi(2)).sum::<f64>() <= radius * radius {
                        return p;
                    }
                }
            }
            Target3::Surface(s) => loop {
                let p = uniform_in(rng, self.target_box);
                if s.contains(p) {
                    return p;
                }
            },
        }
    }

    /// δ uniform in the insertion range, c uniform on the disc of radius `max_command`.
    fn random_control(&self, settings: &SearchSettings, rng: &mut ChaCha8Rng) -> [f64; 3] {
        let ([lo, hi], m) = (settings.insertion_range, settings.max_command);
        let delta = rng.random_range(lo..=hi);
        let r = m * rng.random::<f64>().sqrt();
        let a = rng.random_range(0.0..2.0 * PI);
        [delta, r * a.cos(), r * a.sin()]
    }

    fn steering_control(
        &self,
        settings: &SearchSettings,
        y: &State3,
        reach: Reach,
        sample: Vec3,
    ) -> [f64; 3] {
        let ([lo, hi], m) = (settings.insertion_range, settings.max_command);
        let tip = y.tip().pos;
        let tau = y.frame.column(2);
        let w = v3(sample) - v3(tip);
        let offset = w - tau * tau.dot(&w);
        let [arc, c1, c2] = steering3(
            &y.frame,
            [offset.x, offset.y, offset.z],
            reach.distance,
            reach.curvature,
            self.max_curvature(),
        );
        let norm = c1.hypot(c2);
        let scale = if norm > m { m / norm } else { 1.0 };
        [arc.clamp(lo, hi), c1 * scale, c2 * scale]
    }

    fn prepares(&self) -> bool {
        false
    }

    fn prepare(&self, _: &State3) -> Result<Option<()>> {
        Ok(None)
    }

    fn expand(&self, y: &State3, _: Option<&()>, controls: &[[f64; 3]]) -> Result<Vec<State3>> {
        Ok(self
            .sim
            .expand_states(y, controls, &self.nominal)?
            .into_iter()
            .map(|(y, _)| y)
            .collect())
    }

    fn blocked(&self, y: &State3) -> bool {
        y.collided || y.exited
    }

    fn success(&self, y: &State3) -> bool {
        self.sim.outcome(y).success()
    }
}

/// The 3-D planner's search.
pub type TreeSearch3 = Search<VolumeSpace>;

/// A 3-D plan the search found: controls (δ, c1, c2) and the nominal tip path.
pub type FoundPlan3 = FoundPlan<[f64; 3], Vec3>;

impl TreeSearch3 {
    /// A search from `sim`'s initial state with full steps, seeded by `seed`.
    pub fn new(sim: Arc<Simulator3>, settings: SearchSettings, seed: u64) -> Result<Self> {
        Search::in_space(VolumeSpace::new(sim), settings, seed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::needle3::arc3;
    use crate::sim3::tests::simulator_with;
    use crate::surface::tests::cuboid;
    use crate::surface::Surface;
    use nalgebra::Matrix3;
    use std::time::{Duration, Instant};

    fn settings() -> SearchSettings {
        SearchSettings {
            n_controls: 8,
            goal_bias: 0.2,
            n_candidates: 8,
            max_tree_iterations: 600,
            insertion_range: [3.0, 8.0],
            max_command: 0.95,
            max_stages: 20,
        }
    }

    /// The block of `sim3`'s tests with a box across the straight line from the entry to the target.
    fn blocked(rigid: bool, h: f64) -> Arc<Simulator3> {
        let (v, t) = cuboid([16.0, 19.0, 19.0], [24.0, 21.0, 21.0]);
        Arc::new(simulator_with(
            rigid,
            h,
            vec![Surface::new(&v, &t, "obstacles[0]").unwrap()],
        ))
    }

    fn plan(sim: &Arc<Simulator3>, seed: u64) -> FoundPlan3 {
        let mut search = TreeSearch3::new(sim.clone(), settings(), seed).unwrap();
        let far = Instant::now() + Duration::from_secs(600);
        search
            .run(3_000, far)
            .unwrap()
            .expect("a plan within 3,000 iterations")
    }

    #[test]
    fn plans_go_around_the_obstacle_into_the_target_and_replay_exactly() {
        for (rigid, h) in [(true, 5.0), (false, 5.0)] {
            let sim = blocked(rigid, h);
            let found = plan(&sim, 3);
            let s = sim.config().nominal;
            let (states, _) = sim.rollout(&sim.initial_state(), &found.controls, &[s]).unwrap();
            let end = states.last().unwrap();
            assert!(
                sim.outcome(end).success(),
                "rigid {rigid}: the replayed plan fails"
            );
            let replayed: Vec<Vec3> = states.iter().map(|y| y.tip().pos).collect();
            assert_eq!(
                replayed, found.path,
                "rigid {rigid}: the replay leaves the search's path"
            );
            // The straight line is blocked, so the plan turned: some tip left the line by > 1 mm.
            let off = |p: &Vec3| (p[1] - 20.0).hypot(p[2] - 20.0);
            assert!(
                found.path.iter().any(|p| off(p) > 1.0),
                "rigid {rigid}: {:?}",
                found.path
            );
            let ([lo, hi], m) = (settings().insertion_range, settings().max_command);
            assert!(found
                .controls
                .iter()
                .all(|u| (lo..=hi).contains(&u[0]) && u[1].hypot(u[2]) <= m + 1e-12));
        }
    }

    #[test]
    fn equal_seeds_give_equal_plans_at_any_thread_count() {
        let sim = blocked(false, 5.0);
        let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
        let two = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
        let a = one.install(|| plan(&sim, 11));
        let b = two.install(|| plan(&sim, 11));
        assert_eq!(a, b);
        assert_ne!(a, two.install(|| plan(&sim, 12)), "another seed, another plan");
    }

    #[test]
    fn reachability_matches_the_arc_through_the_sample() {
        // A frame turned off the axes, and the end of an arc of known curvature from it.
        let r: Frame = *nalgebra::Rotation3::from_euler_angles(0.3, -0.7, 1.1).matrix();
        let tip = [1.0, -2.0, 0.5];
        for (k, length) in [([0.02, -0.01], 15.0), ([0.0, 0.05], 20.0), ([1e-7, 0.0], 10.0)] {
            let (end, _) = arc3(tip, &r, k, length);
            let kappa = k[0].hypot(k[1]);
            let (d, c) = reachability3(tip, &r, end);
            let chord = (v3(end) - v3(tip)).norm();
            assert!((d - chord).abs() < 1e-14);
            assert!(
                (c - kappa).abs() < 1e-9 * kappa.max(1e-3),
                "curvature {c} against {kappa}"
            );
            // The steering control redraws the same arc.
            let tau = r.column(2);
            let w = v3(end) - v3(tip);
            let off = w - tau * tau.dot(&w);
            let [arc, c1, c2] = steering3(&r, [off.x, off.y, off.z], d, c, 0.1);
            assert!((arc - length).abs() < 1e-8 * length, "arc {arc} against {length}");
            let (again, _) = arc3(tip, &r, [c1 * 0.1, c2 * 0.1], arc);
            assert!((v3(again) - v3(end)).norm() < 1e-8, "{again:?} against {end:?}");
        }
        // Behind the tip: unreachable; straight ahead: curvature 0.
        let id = Matrix3::identity();
        assert!(reachability3([0.0; 3], &id, [0.1, 0.0, -1.0]).1.is_infinite());
        assert_eq!(reachability3([0.0; 3], &id, [0.0, 0.0, 3.0]), (3.0, 0.0));
    }
}
