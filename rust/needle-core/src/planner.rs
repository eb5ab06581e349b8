//! The planner's search (model §9): a reachability-guided RRT through the simulator, after
//! OMPL's control-based `RRT`, run here so that an iteration costs its steps and little else.
//!
//! A fresh tree grows from the initial state for each plan (and when one stalls). Each iteration
//! samples a tip position (in the target with probability `goal_bias`, else in the tissue), takes
//! the nearest of the `n_candidates` nearest nodes that can reach it along an arc of bounded
//! curvature and not deeper than `max_stages`, and steps it by `n_controls` controls in one
//! batched expansion (the one that steers along that arc, and random ones), keeping the
//! collision-free child whose tip is nearest the sample. Towards a target sample it keeps
//! extending while the sample stays reachable and gets closer ("connect"). A child that meets the
//! success rule ends the search with its plan. Equal seeds give equal trees at any thread count
//! (expansions are deterministic, and a growing band grows only between them).
//!
//! The search is written once, over a [`SearchSpace`]: what a dimension's simulator samples, how
//! its tip reaches a sample and how a node is expanded. [`PlanarSpace`] is the 2-D simulator's
//! ([`TreeSearch`]); `planner3::VolumeSpace` the 3-D one's.

use crate::collision::{Polygon, Target};
use crate::error::{invalid, Result};
use crate::growing::{expand_node, prepare_node, GrowingBand, Prepared};
use crate::kernel::Kernel;
use crate::mesh::{bounding_box, Vec2};
use crate::params::Parameters;
use crate::sim::Simulator;
use crate::state::State;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::f64::consts::{FRAC_PI_2, PI};
use std::sync::Arc;
use std::time::Instant;

/// The planner's own ChaCha stream (Monte Carlo runs use streams 0, 1, …).
const PLANNER_STREAM: u64 = 1 << 63;

/// Distance from a tip at `tip` with heading `heading` to `sample`, and the curvature of the arc
/// that leaves the tip tangentially and passes through it, 2 sin α / d with α the bearing off the
/// heading; a sample behind the tip (|α| >= π/2) gets infinite curvature. A bevel tip reaches the
/// sample iff |curvature| <= κ_max (the reachability-guided metric of needle RRTs).
pub fn reachability(tip: Vec2, heading: f64, sample: Vec2) -> (f64, f64) {
    let (dx, dy) = (sample[0] - tip[0], sample[1] - tip[1]);
    let d = dx.hypot(dy);
    let alpha = wrap_angle(dy.atan2(dx) - heading);
    let curvature = if alpha.abs() < FRAC_PI_2 {
        2.0 * alpha.sin() / d.max(1e-12)
    } else {
        f64::INFINITY
    };
    (d, curvature)
}

/// An angle in (−π, π].
fn wrap_angle(a: f64) -> f64 {
    let r = (a + PI).rem_euclid(2.0 * PI) - PI;
    if r == -PI {
        PI
    } else {
        r
    }
}

/// What a search is asked for, besides the simulator.
#[derive(Debug, Clone, PartialEq)]
pub struct SearchSettings {
    /// Controls tried per expansion, >= 1.
    pub n_controls: usize,
    /// Probability of sampling inside the target, in [0, 1].
    pub goal_bias: f64,
    /// Nodes nearest to a sample among which the nearest that can reach it is expanded, >= 1.
    pub n_candidates: usize,
    /// Iterations after which a tree that found nothing is abandoned for a fresh one, >= 1.
    pub max_tree_iterations: u64,
    /// Insertion lengths plans use, mm, [lo, hi] with 0 < lo <= hi.
    pub insertion_range: [f64; 2],
    /// Largest |c| plans use, in (0, 1].
    pub max_command: f64,
    /// Deepest tree node, in stages, >= 1.
    pub max_stages: usize,
}

impl SearchSettings {
    pub fn validate(&self) -> Result<()> {
        let [lo, hi] = self.insertion_range;
        if self.n_controls < 1 {
            return Err(invalid("n_controls", "must be >= 1"));
        }
        if !(0.0..=1.0).contains(&self.goal_bias) {
            return Err(invalid(
                "goal_bias",
                format!("must be in [0, 1], got {}", self.goal_bias),
            ));
        }
        if self.n_candidates < 1 {
            return Err(invalid("n_candidates", "must be >= 1"));
        }
        if self.max_tree_iterations < 1 {
            return Err(invalid("max_tree_iterations", "must be >= 1"));
        }
        if !(lo > 0.0 && lo <= hi && hi.is_finite()) {
            return Err(invalid(
                "insertion_range",
                format!("must satisfy 0 < lo <= hi, got [{lo}, {hi}]"),
            ));
        }
        if !(self.max_command > 0.0 && self.max_command <= 1.0) {
            return Err(invalid(
                "max_command",
                format!("must be in (0, 1], got {}", self.max_command),
            ));
        }
        if self.max_stages < 1 {
            return Err(invalid("max_stages", "must be >= 1"));
        }
        Ok(())
    }
}

/// What the search needs of a simulator: its states, controls and tip positions, how a tip
/// reaches a sample, what it samples, and how a node is expanded. Random draws come from the
/// search's own stream, in the order the search asks for them.
pub trait SearchSpace: std::fmt::Debug {
    type State: Clone + std::fmt::Debug;
    type Control: Copy + std::fmt::Debug;
    type Point: Copy + std::fmt::Debug;
    /// A state made ready for expansions (on a growing band), kept by its node.
    type Prepared: std::fmt::Debug;

    fn root(&self) -> Self::State;
    fn tip(&self, y: &Self::State) -> Self::Point;
    fn stage(&self, y: &Self::State) -> usize;
    /// |a − b|².
    fn squared_distance(&self, a: Self::Point, b: Self::Point) -> f64;
    /// |a − b|.
    fn distance(&self, a: Self::Point, b: Self::Point) -> f64;
    /// The tip's distance to `sample` and the curvature of the arc that leaves it tangentially
    /// through `sample` (its magnitude is compared with the limit; infinite behind the tip).
    fn reachability(&self, y: &Self::State, sample: Self::Point) -> (f64, f64);
    /// κ_max, 1/mm.
    fn max_curvature(&self) -> f64;
    /// Uniform in the tissue.
    fn sample_tissue(&self, rng: &mut ChaCha8Rng) -> Self::Point;
    /// Uniform in the target.
    fn sample_target(&self, rng: &mut ChaCha8Rng) -> Self::Point;
    /// A control uniform within the plans' ranges.
    fn random_control(&self, settings: &SearchSettings, rng: &mut ChaCha8Rng) -> Self::Control;
    /// The control that steers from `y` along the arc of `reach` towards `sample`, within the
    /// plans' ranges.
    fn steering_control(
        &self,
        settings: &SearchSettings,
        y: &Self::State,
        reach: Reach,
        sample: Self::Point,
    ) -> Self::Control;
    /// Whether expansions can be prepared ([`prepare`](Self::prepare) may return Some).
    fn prepares(&self) -> bool;
    /// `y` made ready for expansions, or None where that cannot be done (full steps then).
    fn prepare(&self, y: &Self::State) -> Result<Option<Self::Prepared>>;
    /// The children of `y` under `controls`, from its preparation when it has one.
    fn expand(
        &self,
        y: &Self::State,
        prepared: Option<&Self::Prepared>,
        controls: &[Self::Control],
    ) -> Result<Vec<Self::State>>;
    /// Collided or out of the tissue: not a node.
    fn blocked(&self, y: &Self::State) -> bool;
    /// Meets the success rule.
    fn success(&self, y: &Self::State) -> bool;
}

/// The 2-D simulator as a search space, expanding on its growing band when it has one.
#[derive(Debug)]
pub struct PlanarSpace {
    sim: Arc<Simulator>,
    band: Option<Arc<GrowingBand>>,
    nominal: Parameters,
    tissue: Polygon,
    bbox: [Vec2; 2],
    /// The target polygon's box, sampled from by rejection (unused for a disc).
    target_box: [Vec2; 2],
}

impl PlanarSpace {
    pub fn new(sim: Arc<Simulator>, band: Option<Arc<GrowingBand>>) -> Result<Self> {
        if let Some(b) = &band {
            b.check_simulator(&*sim)?;
        }
        let tissue = sim.config().tissue.clone();
        let target_box = match &sim.config().target {
            Target::Disc { .. } => [[0.0; 2]; 2],
            Target::Polygon(poly) => bounding_box(&poly.vertices()),
        };
        Ok(Self {
            nominal: sim.config().nominal,
            bbox: bounding_box(&tissue),
            tissue: Polygon::new(&tissue),
            target_box,
            sim,
            band,
        })
    }
}

impl SearchSpace for PlanarSpace {
    type State = State;
    type Control = [f64; 2];
    type Point = Vec2;
    type Prepared = Prepared<State, Kernel>;

    fn root(&self) -> State {
        self.sim.initial_state()
    }

    fn tip(&self, y: &State) -> Vec2 {
        y.tip().pos
    }

    fn stage(&self, y: &State) -> usize {
        y.stage
    }

    fn squared_distance(&self, p: Vec2, q: Vec2) -> f64 {
        (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)
    }

    fn distance(&self, p: Vec2, q: Vec2) -> f64 {
        (p[0] - q[0]).hypot(p[1] - q[1])
    }

    fn reachability(&self, y: &State, sample: Vec2) -> (f64, f64) {
        reachability(y.tip().pos, y.heading, sample)
    }

    fn max_curvature(&self) -> f64 {
        self.sim.config().needle.max_curvature
    }

    /// Rejection from the tissue's bounding box.
    fn sample_tissue(&self, rng: &mut ChaCha8Rng) -> Vec2 {
        let [lo, hi] = self.bbox;
        loop {
            let p = [rng.random_range(lo[0]..=hi[0]), rng.random_range(lo[1]..=hi[1])];
            if self.tissue.contains(p) {
                return p;
            }
        }
    }

    fn sample_target(&self, rng: &mut ChaCha8Rng) -> Vec2 {
        match &self.sim.config().target {
            Target::Disc { center, radius } => {
                let r = radius * rng.random::<f64>().sqrt();
                let a = rng.random_range(0.0..2.0 * PI);
                [center[0] + r * a.cos(), center[1] + r * a.sin()]
            }
            Target::Polygon(poly) => {
                let [lo, hi] = self.target_box;
                loop {
                    let p = [rng.random_range(lo[0]..=hi[0]), rng.random_range(lo[1]..=hi[1])];
                    if poly.contains(p) {
                        return p;
                    }
                }
            }
        }
    }

    fn random_control(&self, settings: &SearchSettings, rng: &mut ChaCha8Rng) -> [f64; 2] {
        let ([lo, hi], m) = (settings.insertion_range, settings.max_command);
        [rng.random_range(lo..=hi), rng.random_range(-m..=m)]
    }

    fn steering_control(&self, settings: &SearchSettings, _: &State, reach: Reach, _: Vec2) -> [f64; 2] {
        let ([lo, hi], m) = (settings.insertion_range, settings.max_command);
        // sin α, α the bearing off the heading; the arc is taken as d·sin α / sin(sin α), which
        // is d·α/sin α to O(α⁴) (kept: the 2-D planner's plans depend on it).
        let half_turn = 0.5 * reach.curvature * reach.distance;
        let arc = if half_turn.abs() < 1e-9 {
            reach.distance
        } else {
            reach.distance * half_turn / half_turn.sin()
        };
        let command = reach.curvature / self.max_curvature();
        [arc.clamp(lo, hi), command.clamp(-m, m)]
    }

    fn prepares(&self) -> bool {
        self.band.is_some()
    }

    fn prepare(&self, y: &State) -> Result<Option<Prepared<State, Kernel>>> {
        prepare_node(&*self.sim, self.band.as_deref(), y)
    }

    fn expand(
        &self,
        y: &State,
        prepared: Option<&Prepared<State, Kernel>>,
        controls: &[[f64; 2]],
    ) -> Result<Vec<State>> {
        expand_node(
            &*self.sim,
            self.band.as_deref(),
            y,
            prepared,
            controls,
            &self.nominal,
        )
    }

    fn blocked(&self, y: &State) -> bool {
        y.collided || y.exited
    }

    fn success(&self, y: &State) -> bool {
        self.sim.outcome(y).success()
    }
}

/// A tree node: a state, the control that made it from its parent, and that parent.
#[derive(Debug)]
struct Node<S: SearchSpace> {
    state: S::State,
    /// None at the root.
    control: Option<S::Control>,
    /// None at the root.
    parent: Option<usize>,
    /// The state made ready for expansions on the growing band, once it has been expanded there: a
    /// node is often expanded again (towards other samples), and the band only grows, so the
    /// same preparation serves every time.
    prepared: Option<Arc<S::Prepared>>,
}

/// The node to extend towards a sample: its index, its tip's distance to the sample and the
/// curvature of the arc through it ([`SearchSpace::reachability`]).
#[derive(Debug, Clone, Copy)]
pub struct Reach {
    pub node: usize,
    pub distance: f64,
    pub curvature: f64,
}

/// The 2-D planner's search.
pub type TreeSearch = Search<PlanarSpace>;

impl TreeSearch {
    /// A search from `sim`'s initial state, expanding on `band` (a growing condensed band of `sim`)
    /// or with full steps.
    pub fn new(
        sim: Arc<Simulator>,
        band: Option<Arc<GrowingBand>>,
        settings: SearchSettings,
        seed: u64,
    ) -> Result<Self> {
        settings.validate()?;
        Search::in_space(PlanarSpace::new(sim, band)?, settings, seed)
    }
}

/// One planning run's search, resumable: [`run`](Self::run) returns at a plan or at its budget and
/// continues from there when called again.
#[derive(Debug)]
pub struct Search<S: SearchSpace> {
    space: S,
    settings: SearchSettings,
    rng: ChaCha8Rng,
    root: S::State,
    tree: Vec<Node<S>>,
    tree_iterations: u64,
    iterations: u64,
    trees: u64,
    /// Simulator steps taken (children of every expansion).
    steps: u64,
    /// Nodes of the trees already abandoned.
    old_nodes: u64,
    /// Scratch for the nearest-candidate query: (squared distance, node).
    scratch: Vec<(f64, usize)>,
}

impl<S: SearchSpace> Search<S> {
    /// A search in `space` from its root, seeded by `seed`.
    pub fn in_space(space: S, settings: SearchSettings, seed: u64) -> Result<Self> {
        settings.validate()?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(PLANNER_STREAM);
        Ok(Self {
            root: space.root(),
            space,
            settings,
            rng,
            tree: Vec::new(),
            tree_iterations: 0,
            iterations: 0,
            trees: 0,
            steps: 0,
            old_nodes: 0,
            scratch: Vec::new(),
        })
    }

    pub fn space(&self) -> &S {
        &self.space
    }

    /// Iterations attempted so far.
    pub fn iterations(&self) -> u64 {
        self.iterations
    }

    /// Trees grown so far.
    pub fn trees(&self) -> u64 {
        self.trees
    }

    /// Simulator steps taken so far.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// Nodes in all trees grown so far.
    pub fn tree_size(&self) -> u64 {
        self.old_nodes + self.tree.len() as u64
    }

    /// Iterates until a child meets the success rule (its plan returned; the tree goes on growing
    /// from there unless [`new_tree`](Self::new_tree) is called), until `max_iterations`
    /// iterations in all, or until `deadline`.
    pub fn run(
        &mut self,
        max_iterations: u64,
        deadline: Instant,
    ) -> Result<Option<FoundPlan<S::Control, S::Point>>> {
        while self.iterations < max_iterations && Instant::now() < deadline {
            if self.tree.is_empty() || self.tree_iterations >= self.settings.max_tree_iterations {
                self.old_nodes += self.tree.len() as u64;
                self.trees += 1;
                self.tree.clear();
                self.tree.push(Node {
                    state: self.root.clone(),
                    control: None,
                    parent: None,
                    prepared: None,
                });
                self.tree_iterations = 0;
            }
            self.iterations += 1;
            self.tree_iterations += 1;
            let (sample, in_target) = self.sample_tip();
            let Some(reach) = self.nearest_reachable(sample) else {
                continue;
            };
            if let Some(plan) = self.connect(reach, sample, in_target)? {
                return Ok(Some(plan));
            }
        }
        Ok(None)
    }

    /// The next iteration starts a fresh tree (after a plan is kept, so that the next one is not
    /// its branch again).
    pub fn new_tree(&mut self) {
        self.tree_iterations = self.settings.max_tree_iterations;
    }

    /// A tip position: with probability `goal_bias` uniform in the target, else uniform in the
    /// tissue; and whether it was drawn from the target.
    fn sample_tip(&mut self) -> (S::Point, bool) {
        if self.rng.random::<f64>() < self.settings.goal_bias {
            return (self.space.sample_target(&mut self.rng), true);
        }
        (self.space.sample_tissue(&mut self.rng), false)
    }

    /// Among the `n_candidates` nodes nearest to `sample` and the tree's frontier (its newest
    /// quarter, at least 32 nodes), the nearest one shallower than `max_stages` from which the tip
    /// reaches it with curvature within the plans' limit. The frontier keeps the growth going
    /// where it just went: without it, dead ends near the target (a branch against an obstacle)
    /// stay the nearest nodes and the tree stalls (measured: 2-4x the iterations per plan).
    fn nearest_reachable(&mut self, sample: S::Point) -> Option<Reach> {
        let limit = self.curvature_limit();
        let n = self.tree.len();
        // The frontier: the newest quarter of the tree (at least 32 nodes), always candidates.
        let newest = n.saturating_sub((n / 4).max(32));
        self.scratch.clear();
        let space = &self.space;
        self.scratch.extend(
            self.tree
                .iter()
                .enumerate()
                .map(|(i, node)| (space.squared_distance(space.tip(&node.state), sample), i)),
        );
        let by_distance = |a: &(f64, usize), b: &(f64, usize)| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1));
        let older = &mut self.scratch[..newest];
        let k = self.settings.n_candidates.min(older.len());
        if k > 0 && k < older.len() {
            older.select_nth_unstable_by(k - 1, by_distance);
        }
        self.scratch.copy_within(newest..n, k);
        let candidates = &mut self.scratch[..k + (n - newest)];
        candidates.sort_unstable_by(by_distance);
        candidates.iter().find_map(|&(_, i)| {
            let y = &self.tree[i].state;
            let (distance, curvature) = space.reachability(y, sample);
            (curvature.abs() <= limit && space.stage(y) < self.settings.max_stages).then_some(Reach {
                node: i,
                distance,
                curvature,
            })
        })
    }

    fn curvature_limit(&self) -> f64 {
        self.settings.max_command * self.space.max_curvature()
    }

    /// `n_controls` controls within the plans' ranges: first the one that steers along the arc of
    /// `reach`, then random ones (drawn for all `n_controls`, the first then replaced).
    fn sample_controls(&mut self, reach: Reach, sample: S::Point) -> Vec<S::Control> {
        let mut controls: Vec<S::Control> = (0..self.settings.n_controls)
            .map(|_| self.space.random_control(&self.settings, &mut self.rng))
            .collect();
        controls[0] =
            self.space
                .steering_control(&self.settings, &self.tree[reach.node].state, reach, sample);
        controls
    }

    /// Steps node `reach.node` by [`sample_controls`](Self::sample_controls) in one batched
    /// expansion; the collision-free child whose tip is nearest `sample` (not added), or None.
    fn extend(&mut self, reach: Reach, sample: S::Point) -> Result<Option<Node<S>>> {
        let controls = self.sample_controls(reach, sample);
        let prepared = self.prepared(reach.node)?;
        let children = self
            .space
            .expand(&self.tree[reach.node].state, prepared.as_deref(), &controls)?;
        self.steps += controls.len() as u64;
        let space = &self.space;
        let gap = |y: &S::State| space.distance(space.tip(y), sample);
        let best = children
            .into_iter()
            .zip(controls)
            .filter(|(y, _)| !space.blocked(y))
            .min_by(|a, b| gap(&a.0).total_cmp(&gap(&b.0)));
        Ok(best.map(|(state, control)| Node {
            state,
            control: Some(control),
            parent: Some(reach.node),
            prepared: None,
        }))
    }

    /// Node `i` made ready for an expansion (kept for the next time); None where the space
    /// cannot prepare it (tried again next time: other nodes may have grown the band meanwhile).
    fn prepared(&mut self, i: usize) -> Result<Option<Arc<S::Prepared>>> {
        if !self.space.prepares() {
            return Ok(None);
        }
        if self.tree[i].prepared.is_none() {
            self.tree[i].prepared = self.space.prepare(&self.tree[i].state)?.map(Arc::new);
        }
        Ok(self.tree[i].prepared.clone())
    }

    /// Extends towards a tissue sample once; towards a target sample keeps extending while it stays
    /// reachable and gets closer, so that a branch that gets close also gets in. A child that
    /// succeeds (not added) ends it with its plan.
    fn connect(
        &mut self,
        mut reach: Reach,
        sample: S::Point,
        in_target: bool,
    ) -> Result<Option<FoundPlan<S::Control, S::Point>>> {
        let limit = self.curvature_limit();
        for _ in 0..if in_target { self.settings.max_stages } else { 1 } {
            let Some(node) = self.extend(reach, sample)? else {
                return Ok(None);
            };
            if self.space.success(&node.state) {
                return Ok(Some(self.plan_to(&node)));
            }
            let stage = self.space.stage(&node.state);
            let (distance, curvature) = self.space.reachability(&node.state, sample);
            self.tree.push(node);
            if stage >= self.settings.max_stages {
                return Ok(None);
            }
            if curvature.is_nan() || curvature.abs() > limit || distance >= reach.distance {
                return Ok(None);
            }
            reach = Reach {
                node: self.tree.len() - 1,
                distance,
                curvature,
            };
        }
        Ok(None)
    }

    /// The plan from the root to `node`.
    fn plan_to(&self, node: &Node<S>) -> FoundPlan<S::Control, S::Point> {
        let mut controls = Vec::new();
        let mut path = vec![self.space.tip(&node.state)];
        controls.extend(node.control);
        let mut at = node.parent;
        while let Some(i) = at {
            let n = &self.tree[i];
            path.push(self.space.tip(&n.state));
            controls.extend(n.control);
            at = n.parent;
        }
        controls.reverse();
        path.reverse();
        FoundPlan { controls, path }
    }
}

/// A plan the search found: its controls (T) and its nominal tip path (T+1), tissue frame.
#[derive(Debug, Clone, PartialEq)]
pub struct FoundPlan<C = [f64; 2], P = Vec2> {
    pub controls: Vec<C>,
    pub path: Vec<P>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reachability_matches_the_arc_through_the_sample() {
        // A sample on the unit circle's arc from the origin heading +x: centre (0, 1), curvature 1.
        let a: f64 = 0.7;
        let sample = [a.sin(), 1.0 - a.cos()];
        let (d, k) = reachability([0.0, 0.0], 0.0, sample);
        assert!((d - sample[0].hypot(sample[1])).abs() < 1e-15);
        assert!((k - 1.0).abs() < 1e-12, "curvature {k}");
        // Mirrored: negative curvature; behind the tip: unreachable; the heading wraps.
        assert!((reachability([0.0, 0.0], 0.0, [sample[0], -sample[1]]).1 + 1.0).abs() < 1e-12);
        assert!(reachability([0.0, 0.0], 0.0, [-1.0, 0.1]).1.is_infinite());
        assert!((reachability([0.0, 0.0], 2.0 * PI, sample).1 - 1.0).abs() < 1e-12);
    }
}
