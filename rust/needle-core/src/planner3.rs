//! The planner's search in 3-D (model §9 with the tip of model §14): the 3-D simulator as a
//! [`SearchSpace`], so the one search of `planner` grows its trees.
//!
//! A tip at P with tangent τ reaches a sample q along a circular arc iff q lies in front of it and
//! the arc's curvature 2 sin α / |q − P| (α the angle between τ and q − P) is within the limit: the
//! curvature-bounded reachable cone. The arc lies in the plane of τ and q − P, so the steering
//! control points the curvature vector along the component of q − P normal to τ. In deforming
//! tissue the nodes expand on a growing band (`growing`, the same as in 2-D) when one is given.

use crate::error::Result;
use crate::growing::{expand_node, prepare_node, GrowingBand, Prepared};
use crate::kernel3::Kernel3;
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

/// The 3-D simulator as a search space, expanding on its growing band when it has one.
#[derive(Debug)]
pub struct VolumeSpace {
    sim: Arc<Simulator3>,
    band: Option<Arc<GrowingBand<3>>>,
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
    pub fn new(sim: Arc<Simulator3>, band: Option<Arc<GrowingBand<3>>>) -> Result<Self> {
        if let Some(b) = &band {
            b.check_simulator(&*sim)?;
        }
        let target_box = match &sim.config().target {
            Target3::Sphere { .. } => [[0.0; 3]; 2],
            Target3::Surface(s) => box_of(&s.vertices()),
        };
        Ok(Self {
            nominal: sim.config().nominal,
            bbox: box_of(&sim.tissue().mesh().nodes),
            target_box,
            sim,
            band,
        })
    }

    pub fn simulator(&self) -> &Arc<Simulator3> {
        &self.sim
    }
}

impl SearchSpace for VolumeSpace {
    type State = State3;
    type Control = [f64; 3];
    type Point = Vec3;
    type Prepared = Prepared<State3, Kernel3>;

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
            if self.sim.holds(&self.sim.material_point(p)) {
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
        self.band.is_some()
    }

    fn prepare(&self, y: &State3) -> Result<Option<Prepared<State3, Kernel3>>> {
        prepare_node(&*self.sim, self.band.as_deref(), y)
    }

    fn expand(
        &self,
        y: &State3,
        prepared: Option<&Prepared<State3, Kernel3>>,
        controls: &[[f64; 3]],
    ) -> Result<Vec<State3>> {
        expand_node(
            &*self.sim,
            self.band.as_deref(),
            y,
            prepared,
            controls,
            &self.nominal,
        )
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
    /// A search from `sim`'s initial state, expanding on `band` (a growing condensed band of `sim`)
    /// or with full steps, seeded by `seed`.
    pub fn new(
        sim: Arc<Simulator3>,
        band: Option<Arc<GrowingBand<3>>>,
        settings: SearchSettings,
        seed: u64,
    ) -> Result<Self> {
        settings.validate()?;
        Search::in_space(VolumeSpace::new(sim, band)?, settings, seed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::needle3::arc3;
    use crate::sim3::tests::simulator_with;
    use crate::surface::tests::cuboid;
    use crate::surface::Surface;
    use crate::tet::distance as dist3;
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
        let mut search = TreeSearch3::new(sim.clone(), None, settings(), seed).unwrap();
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

    /// A search's plan, tree size and steps, on `band` or with full steps.
    fn search_on(
        sim: &Arc<Simulator3>,
        band: Option<Arc<GrowingBand<3>>>,
        seed: u64,
    ) -> (FoundPlan3, u64, u64) {
        let mut search = TreeSearch3::new(sim.clone(), band, settings(), seed).unwrap();
        let far = Instant::now() + Duration::from_secs(600);
        let found = search
            .run(3_000, far)
            .unwrap()
            .expect("a plan within 3,000 iterations");
        (found, search.tree_size(), search.steps())
    }

    #[test]
    fn on_a_growing_band_the_search_finds_the_full_steps_plan_at_any_thread_count() {
        let sim = blocked(false, 5.0);
        let (full, size, steps) = search_on(&sim, None, 3);
        let unbounded = Arc::new(GrowingBand::new(&*sim, 1 << 30).unwrap());
        let _ = search_on(&sim, Some(unbounded.clone()), 3);
        // Unbounded, and bounded to what the root's expansion takes in, so that the band stops
        // growing after it (the nodes it does not cover take full steps).
        let first = GrowingBand::new(&*sim, 1 << 30).unwrap();
        first.prepare(&*sim, &sim.initial_state()).unwrap();
        let half = 8 * first.len().pow(2);
        for max_bytes in [1 << 30, half] {
            let band = Arc::new(GrowingBand::new(&*sim, max_bytes).unwrap());
            let (on_band, size_b, steps_b) = search_on(&sim, Some(band.clone()), 3);
            assert_eq!(
                (size_b, steps_b),
                (size, steps),
                "bound {max_bytes}: another tree"
            );
            assert!(
                !band.is_empty() && band.nbytes() <= max_bytes,
                "bound {max_bytes}: {} B",
                band.nbytes()
            );
            if max_bytes == half {
                assert!(
                    band.len() < unbounded.len(),
                    "{} dofs: the bound did not stop it",
                    band.len()
                );
            }
            assert_eq!(on_band.controls.len(), full.controls.len());
            for (a, b) in on_band.controls.iter().zip(&full.controls) {
                assert!((0..3).all(|k| (a[k] - b[k]).abs() <= 1e-9), "{a:?} against {b:?}");
            }
            for (a, b) in on_band.path.iter().zip(&full.path) {
                assert!(dist3(*a, *b) <= 1e-9, "{a:?} against {b:?}");
            }
        }
        let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
        let two = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
        let at = |pool: &rayon::ThreadPool| {
            pool.install(|| search_on(&sim, Some(Arc::new(GrowingBand::new(&*sim, 1 << 30).unwrap())), 5).0)
        };
        assert_eq!(at(&one), at(&two));
    }

    #[test]
    fn a_partial_state_is_refused_where_its_whole_field_is_read_and_rebuilds_exactly() {
        let sim = blocked(false, 5.0);
        let band = GrowingBand::new(&*sim, 1 << 30).unwrap();
        let s = sim.config().nominal;
        let controls = [[4.0, 0.3, -0.2], [5.0, -0.4, 0.1]];
        let (mut y_full, mut y_band) = (sim.initial_state(), sim.initial_state());
        for _ in 0..4 {
            let full = sim.expand_states(&y_full, &controls, &s).unwrap();
            let on_band = band.expand_states(&*sim, &y_band, &controls, &s).unwrap();
            for ((a, _), (b, _)) in full.iter().zip(&on_band) {
                assert!(b.partial.is_some());
                assert!(dist3(a.tip().pos, b.tip().pos) <= 1e-9);
                let rebuilt = sim.exact_state(b).unwrap();
                let worst = a
                    .displacements
                    .iter()
                    .zip(rebuilt.displacements.iter())
                    .map(|(p, q)| (p - q).abs())
                    .fold(0.0, f64::max);
                assert!(worst <= 1e-12, "field {worst} mm apart");
            }
            (y_full, y_band) = (full[0].0.clone(), on_band[0].0.clone());
        }
        let err = sim.step(&y_band, [3.0, 0.0, 0.0], &s).unwrap_err().to_string();
        assert!(err.contains("partial"), "{err}");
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
