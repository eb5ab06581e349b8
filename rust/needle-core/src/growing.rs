//! The planner's condensed tissue (model §11): a band that grows with the explored region.
//!
//! A planner's tree spans the tissue, so no band around one plan serves it. Instead the band S
//! starts empty and, before a node is expanded, takes in the free dofs of the nodes within reach of
//! that node's tip (what its step reads: the kernel and the cut's look-ahead), each with its
//! compliance column K̂(ν)⁻¹ e_j solved once and shared by every node of every tree. A child's
//! increment is then ΔU = C_{E,J} Δf_J on the dofs E it keeps exact: those near its parent's tip
//! and those its shaft's points read, not the whole band (two children in three are never
//! expanded). A state made this way (a *partial* state) carries its cumulative load, so that the
//! dofs it reads but does not hold exactly are filled in (U_d = base_d + Σ_j C_{d,j} F_j) before
//! it is expanded (once: the planner keeps a node's preparation for its later expansions), and its
//! whole field can be rebuilt with one solve for anything else. A child holds its cumulative load
//! sparsely, its parent's shared and its own step's merged in. The band
//! grows only between expansions, never during the stepping of one, so results do not
//! depend on the thread count; and when it would exceed its memory bound it stops growing and the
//! nodes it does not cover are expanded with full steps (exact either way).
//!
//! The band is the same in the plane and in space (`D` = 2 or 3, model §14): what it needs of a
//! simulator's states and steps is a [`GrowingHost`], which both simulators are.
//!
//! Entry points: [`GrowingBand::expand`] (a node's children as snapshots, 2-D), or
//! [`GrowingBand::prepare`] then [`GrowingBand::expand_prepared`] for a planner that keeps the
//! preparation; a child's step is solved by a [`GrowingSolver`].

use crate::condensed::{length, BandSimulator, BandSource};
use crate::error::{invalid, CoreError, Result};
use crate::fem::{ElasticMesh, Elasticity};
use crate::kernel::Kernel;
use crate::kernel3::Kernel3;
use crate::loads::Rhs;
use crate::params::{Parameters, Parameters3};
use crate::sim::{Simulator, Trajectory};
use crate::sim3::{Simulator3, Trajectory3};
use crate::solver::{probe_on_band, FullSolver, OnBandOrFull, TissueSolver};
use crate::state::{Partial, Snapshot, State, StepInfo};
use crate::state3::{State3, StepInfo3};
use rayon::prelude::*;
use std::borrow::Cow;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, RwLock, RwLockReadGuard};

static NEXT_ID: AtomicU64 = AtomicU64::new(1);

/// Columns solved together when the band grows: 16 in the plane (a growth takes in ~20 dofs), 64 in
/// space, where growths take in hundreds (block3d's deforming planner: first plan 9.7 and 7.4 s
/// against 12.4 and 9.7 s with 16, seeds 0 and 1; 128 was no faster and leaves a growth below 128
/// dofs to one thread).
const fn block_columns(dimension: usize) -> usize {
    if dimension == 3 {
        64
    } else {
        16
    }
}

/// |q − p| <= r without a square root.
fn within<const D: usize>(q: [f64; D], p: [f64; D], r: f64) -> bool {
    let d2 = (1..D).fold((q[0] - p[0]) * (q[0] - p[0]), |s, c| {
        s + (q[c] - p[c]) * (q[c] - p[c])
    });
    d2 <= r * r
}

/// What a growing band needs of a simulator besides its [`BandSource`]: its states' fields, tips
/// and shafts, the kernel around a tip, full children, and one step from a prepared parent solved
/// by a [`GrowingSolver`].
pub trait GrowingHost<const D: usize>: BandSimulator<D> + Sync {
    type State: Clone + Send + Sync + std::fmt::Debug;
    type Info: Send;
    type Control: Copy + Sync;
    type Params: Sync;
    type Kernel: Clone + Send + Sync + std::fmt::Debug;

    fn tip_position(y: &Self::State) -> [f64; D];
    fn partial(y: &Self::State) -> Option<&Arc<Partial>>;
    fn displacements(y: &Self::State) -> &Arc<Vec<f64>>;
    /// Replaces the state's field and its partial record.
    fn set_field(y: &mut Self::State, u: Arc<Vec<f64>>, partial: Option<Arc<Partial>>);
    /// Nodes of the elements that hold the state's shaft points inside the tissue.
    fn shaft_nodes(&self, y: &Self::State) -> Vec<usize>;
    fn tip_kernel(&self, y: &Self::State) -> Self::Kernel;
    /// The state with its field exact everywhere (a partial one rebuilt with one solve).
    fn exact<'a>(&self, y: &'a Self::State) -> Result<Cow<'a, Self::State>>;
    /// The children of an exact state with full steps.
    fn full_children(
        &self,
        y: &Self::State,
        controls: &[Self::Control],
        s: &Self::Params,
    ) -> Result<Vec<(Self::State, Self::Info)>>;
    /// One step from `prepared` under `u`, solved by `solver`, its first kernel the parent's; the
    /// child carries the solver's partial record.
    fn step_on_band(
        &self,
        prepared: &Prepared<Self::State, Self::Kernel>,
        u: Self::Control,
        s: &Self::Params,
        solver: GrowingSolver<'_, D, Self::Mesh>,
    ) -> Result<(Self::State, Self::Info)>;
}

/// The growing band of one simulator for the nominal ν, in `D` dimensions.
#[derive(Debug)]
pub struct GrowingBand<const D: usize = 2> {
    id: u64,
    sim_id: u64,
    poisson_ratio: f64,
    /// Nodes within this distance of a tip join the band before a step from it, mm.
    radius: f64,
    /// A step whose tip moves farther than this (material frame) could read beyond `radius`: it
    /// is taken with a full solve instead, mm.
    max_move: f64,
    max_bytes: usize,
    dofs: RwLock<BandDofs>,
}

/// The band's dofs in the order they joined, and their compliance.
#[derive(Debug, Default)]
pub struct BandDofs {
    /// Band index → free dof.
    free: Vec<usize>,
    /// Band index → global dof (D·node + component).
    global: Vec<usize>,
    /// Free dof → band index, `u32::MAX` outside the band.
    position: Vec<u32>,
    /// `columns[b][a]` = C[S_a, S_b], each column as long as the band.
    columns: Vec<Vec<f64>>,
}

fn elasticity_of<'a, const D: usize, M: ElasticMesh>(
    source: &BandSource<'a, D, M>,
) -> Result<&'a Elasticity<M>> {
    source
        .elasticity
        .ok_or_else(|| invalid("band", "rigid tissue has no compliance to condense"))
}

impl<const D: usize> GrowingBand<D> {
    /// An empty band for `sim`'s nominal ν, bounded to `max_bytes` of compliance.
    pub fn new<S: BandSimulator<D>>(sim: &S, max_bytes: usize) -> Result<Self> {
        let source = sim.band_source();
        let el = elasticity_of(&source)?;
        // A tip moves at most δ_max(1 + e_δ)/stretch: 1.06 δ_max measured on the default scene; a
        // step beyond this bound is taken with a full solve (exact either way).
        let max_move = 1.5 * source.insertion_max;
        Ok(Self {
            id: NEXT_ID.fetch_add(1, Ordering::Relaxed),
            sim_id: source.id,
            poisson_ratio: source.poisson_ratio,
            // The kernel and two element sizes around the new tip (Band's reach), which lies within
            // max_move of the old one, and a further insertion for the cut's fixed-point iterates.
            radius: source.kernel_radius + 2.0 * source.circumradius + max_move + source.insertion_max,
            max_move,
            max_bytes,
            dofs: RwLock::new(BandDofs {
                position: vec![u32::MAX; el.n_free()],
                ..BandDofs::default()
            }),
        })
    }

    pub fn id(&self) -> u64 {
        self.id
    }

    pub fn poisson_ratio(&self) -> f64 {
        self.poisson_ratio
    }

    pub fn max_move(&self) -> f64 {
        self.max_move
    }

    /// Nodes within this distance of a tip join the band before a step from it, mm.
    pub fn radius(&self) -> f64 {
        self.radius
    }

    pub fn max_bytes(&self) -> usize {
        self.max_bytes
    }

    /// Band dofs |S| now.
    pub fn len(&self) -> usize {
        self.read().free.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Bytes of the compliance now.
    pub fn nbytes(&self) -> usize {
        8 * self.read().columns.iter().map(Vec::len).sum::<usize>()
    }

    /// The dofs and compliance, for stepping (no growth while it is held).
    pub fn read(&self) -> RwLockReadGuard<'_, BandDofs> {
        self.dofs.read().unwrap_or_else(|e| e.into_inner())
    }

    pub fn check_simulator<S: BandSimulator<D>>(&self, sim: &S) -> Result<()> {
        if self.sim_id != sim.band_source().id {
            return Err(invalid("band", "was set up for a different simulator"));
        }
        Ok(())
    }

    /// Takes in the free dofs of the nodes within `radius` of `tip` (material frame), solving their
    /// columns (in parallel, each solve sequential and so the same whichever thread runs it), and
    /// returns the free dofs near `tip` (what a step from there reads and [`BandDofs::prepared`]
    /// fills in). None when taking them in would exceed the memory bound: the band is left as it was.
    pub fn cover<S: BandSimulator<D>>(&self, sim: &S, tip: [f64; D]) -> Result<Option<Vec<usize>>> {
        self.check_simulator(sim)?;
        let source = sim.band_source();
        let el = elasticity_of(&source)?;
        let free_index = el.free_index();
        let near: Vec<(usize, usize)> = source
            .nodes
            .iter()
            .enumerate()
            .filter(|(_, &q)| within(q, tip, self.radius))
            .flat_map(|(i, _)| (D * i..D * i + D).map(|g| (free_index[g], g)))
            .filter(|&(f, _)| f != usize::MAX)
            .collect();
        let new: Vec<(usize, usize)> = {
            let dofs = self.read();
            near.iter()
                .copied()
                .filter(|&(f, _)| dofs.position[f] == u32::MAX)
                .collect()
        };
        let near = near.into_iter().map(|(f, _)| f).collect();
        if new.is_empty() {
            return Ok(Some(near));
        }
        let n = self.len() + new.len();
        if 8 * n * n > self.max_bytes {
            return Ok(None);
        }
        let n_free = el.n_free();
        // Blocks of the new dofs in their (deterministic) order, of near-equal sizes up to
        // `block_columns` (a 2-D growth of ~20 dofs: two blocks of ten, not 16 and 4): the same
        // solves whatever the thread count.
        let block = new.len().div_ceil(new.len().div_ceil(block_columns(D)));
        let solved: Vec<Vec<f64>> = new
            .par_chunks(block)
            .map(|block| {
                let mut x = vec![0.0; n_free * block.len()];
                for (k, &(f, _)) in block.iter().enumerate() {
                    x[k * n_free + f] = 1.0;
                }
                el.solve_free_columns_in_place(self.poisson_ratio, &mut x, block.len())?;
                Ok(x.chunks_exact(n_free).map(<[f64]>::to_vec).collect::<Vec<_>>())
            })
            .collect::<Result<Vec<_>>>()?
            .into_iter()
            .flatten()
            .collect();
        if solved.iter().flatten().any(|v| !v.is_finite()) {
            return Err(CoreError::Numerical(
                "growing band compliance is not finite".into(),
            ));
        }
        let mut dofs = self.dofs.write().unwrap_or_else(|e| e.into_inner());
        for &(f, g) in &new {
            dofs.position[f] = dofs.free.len() as u32;
            dofs.free.push(f);
            dofs.global.push(g);
        }
        let BandDofs { free, columns, .. } = &mut *dofs;
        // Old columns get the new rows C[S_new, S_b] = (K̂⁻¹ e_new)[S_b] (symmetry); the new columns
        // are the solves read at every band dof.
        let old = columns.len();
        for (b, col) in columns.iter_mut().enumerate() {
            let fb = free[b];
            // Spare room of a quarter, not the doubling `extend` would leave: the columns are
            // the band's memory (measured: peak RSS 410 MB for a 191 MiB band with doubling).
            if col.capacity() < col.len() + solved.len() {
                col.reserve_exact(solved.len() + (col.len() + solved.len()) / 4);
            }
            col.extend(solved.iter().map(|x| x[fb]));
        }
        for x in &solved {
            columns.push(free.iter().map(|&fa| x[fa]).collect());
        }
        debug_assert_eq!(columns.len(), old + solved.len());
        Ok(Some(near))
    }

    /// `y` made ready for an expansion on this band: the band grown to cover it
    /// ([`cover`](Self::cover)) and the parent prepared ([`BandDofs::prepared`]). None when the
    /// band cannot cover it (its memory bound): it is expanded with full steps instead. The same
    /// node prepared again gives the same parent (the band only grows), so a planner may keep it.
    pub fn prepare<H: GrowingHost<D>>(
        &self,
        sim: &H,
        y: &H::State,
    ) -> Result<Option<Prepared<H::State, H::Kernel>>> {
        let Some(near) = self.cover(sim, H::tip_position(y))? else {
            return Ok(None);
        };
        self.read().prepared(self, sim, y, &near).map(Some)
    }

    /// The children of `y` under `controls` on this band (model §11): the band first takes in
    /// what a step from `y` reads (sequentially, so that the children do not depend on the thread
    /// count), then the children step on it and come out partial states, their increments
    /// pending. A node the band cannot cover (its memory bound) is expanded with full steps from
    /// its rebuilt field.
    pub fn expand_states<H: GrowingHost<D>>(
        &self,
        sim: &H,
        y: &H::State,
        controls: &[H::Control],
        s: &H::Params,
    ) -> Result<Vec<(H::State, H::Info)>> {
        self.check_simulator(sim)?;
        match self.prepare(sim, y)? {
            Some(prepared) => self.expand_prepared(sim, &prepared, controls, s),
            None => sim.full_children(&*sim.exact(y)?, controls, s),
        }
    }

    /// One step from the prepared parent for each of `controls` (each as the simulator's
    /// `step_in` on this band); the children are partial states of this band. In sequence: a
    /// child's step on the band is tens of microseconds in 2-D, and handing the children to a
    /// second thread cost more than it saved (default scene, 20 plans at 2 threads: 4.6–5.4 s in
    /// parallel, 3.3–4.4 s in sequence).
    pub fn expand_prepared<H: GrowingHost<D>>(
        &self,
        sim: &H,
        prepared: &Prepared<H::State, H::Kernel>,
        controls: &[H::Control],
        s: &H::Params,
    ) -> Result<Vec<(H::State, H::Info)>> {
        self.check_simulator(sim)?;
        let dofs = self.read();
        let source = sim.band_source();
        controls
            .iter()
            .map(|&u| {
                let solver =
                    GrowingSolver::new(self, &dofs, prepared, H::tip_position(&prepared.parent), &source);
                sim.step_on_band(prepared, u, s, solver)
            })
            .collect()
    }
}

/// A planner node's preparation on `band` ([`GrowingBand::prepare`]); None without a band.
pub fn prepare_node<const D: usize, H: GrowingHost<D>>(
    sim: &H,
    band: Option<&GrowingBand<D>>,
    y: &H::State,
) -> Result<Option<Prepared<H::State, H::Kernel>>> {
    band.map_or(Ok(None), |band| band.prepare(sim, y))
}

/// A planner node's children under `controls`: on `band` from its preparation, or with full
/// steps from its rebuilt field (without a band, or where the band could not cover the node).
pub fn expand_node<const D: usize, H: GrowingHost<D>>(
    sim: &H,
    band: Option<&GrowingBand<D>>,
    y: &H::State,
    prepared: Option<&Prepared<H::State, H::Kernel>>,
    controls: &[H::Control],
    s: &H::Params,
) -> Result<Vec<H::State>> {
    let children = match (prepared, band) {
        (Some(prepared), Some(band)) => band.expand_prepared(sim, prepared, controls, s)?,
        _ => sim.full_children(&*sim.exact(y)?, controls, s)?,
    };
    Ok(children.into_iter().map(|(y, _)| y).collect())
}

impl GrowingBand<2> {
    /// [`Simulator::expand`] on this band ([`expand_states`](Self::expand_states)), the children
    /// with what a user reads of them: their pending increments added.
    pub fn expand(
        &self,
        sim: &Simulator,
        y: &State,
        controls: &[[f64; 2]],
        s: &Parameters,
    ) -> Result<Vec<Snapshot>> {
        let mut children = self.expand_states(sim, y, controls, s)?;
        // What a user reads of a child (its world pose) needs its pending increment.
        let dofs = self.read();
        children
            .iter_mut()
            .for_each(|(child, _)| dofs.settle::<2, Simulator>(child));
        sim.snapshots(children)
    }
}

impl GrowingHost<2> for Simulator {
    type State = State;
    type Info = StepInfo;
    type Control = [f64; 2];
    type Params = Parameters;
    type Kernel = Kernel;

    fn tip_position(y: &State) -> [f64; 2] {
        y.tip().pos
    }

    fn partial(y: &State) -> Option<&Arc<Partial>> {
        y.partial.as_ref()
    }

    fn displacements(y: &State) -> &Arc<Vec<f64>> {
        &y.displacements
    }

    fn set_field(y: &mut State, u: Arc<Vec<f64>>, partial: Option<Arc<Partial>>) {
        y.displacements = u;
        y.partial = partial;
    }

    fn shaft_nodes(&self, y: &State) -> Vec<usize> {
        let mesh = self.mesh();
        y.shaft
            .iter()
            .filter(|p| p.inside())
            .flat_map(|p| mesh.triangles[p.element as usize])
            .collect()
    }

    fn tip_kernel(&self, y: &State) -> Kernel {
        Kernel::around(self.tissue(), y.tip())
    }

    fn exact<'a>(&self, y: &'a State) -> Result<Cow<'a, State>> {
        self.exact_state(y)
    }

    fn full_children(
        &self,
        y: &State,
        controls: &[[f64; 2]],
        s: &Parameters,
    ) -> Result<Vec<(State, StepInfo)>> {
        self.expand_states(y, controls, s)
    }

    fn step_on_band(
        &self,
        prepared: &Prepared<State, Kernel>,
        u: [f64; 2],
        s: &Parameters,
        solver: GrowingSolver<'_, 2, crate::mesh::Mesh>,
    ) -> Result<(State, StepInfo)> {
        let tip = *prepared.parent.tip();
        let mut tissue = Trajectory::starting_at(solver, tip, prepared.tip_kernel.clone());
        let (mut child, info) = self.step_in(&prepared.parent, u, s, &mut tissue)?;
        child.partial = tissue.solver().partial().map(Arc::new);
        Ok((child, info))
    }
}

impl GrowingHost<3> for Simulator3 {
    type State = State3;
    type Info = StepInfo3;
    type Control = [f64; 3];
    type Params = Parameters3;
    type Kernel = Kernel3;

    fn tip_position(y: &State3) -> [f64; 3] {
        y.tip().pos
    }

    fn partial(y: &State3) -> Option<&Arc<Partial>> {
        y.partial.as_ref()
    }

    fn displacements(y: &State3) -> &Arc<Vec<f64>> {
        &y.displacements
    }

    fn set_field(y: &mut State3, u: Arc<Vec<f64>>, partial: Option<Arc<Partial>>) {
        y.displacements = u;
        y.partial = partial;
    }

    fn shaft_nodes(&self, y: &State3) -> Vec<usize> {
        let mesh = self.tissue().mesh();
        y.shaft
            .iter()
            .filter(|p| p.inside())
            .flat_map(|p| mesh.tetrahedra[p.element as usize])
            .collect()
    }

    fn tip_kernel(&self, y: &State3) -> Kernel3 {
        Kernel3::around(self.tissue(), y.tip())
    }

    fn exact<'a>(&self, y: &'a State3) -> Result<Cow<'a, State3>> {
        self.exact_state(y)
    }

    fn full_children(
        &self,
        y: &State3,
        controls: &[[f64; 3]],
        s: &Parameters3,
    ) -> Result<Vec<(State3, StepInfo3)>> {
        self.expand_states(y, controls, s)
    }

    fn step_on_band(
        &self,
        prepared: &Prepared<State3, Kernel3>,
        u: [f64; 3],
        s: &Parameters3,
        solver: GrowingSolver<'_, 3, crate::tet::TetMesh>,
    ) -> Result<(State3, StepInfo3)> {
        let tip = *prepared.parent.tip();
        let mut tissue = Trajectory3::starting_at(solver, tip, prepared.tip_kernel.clone());
        let (mut child, info) = self.step_in(&prepared.parent, u, s, &mut tissue)?;
        child.partial = tissue.solver().partial().map(Arc::new);
        Ok((child, info))
    }
}

/// A parent made ready for an expansion on the band ([`BandDofs::prepared`]).
#[derive(Debug)]
pub struct Prepared<Y, K> {
    /// The parent with its field exact wherever the step reads (not itself partial).
    pub parent: Y,
    pub base: Arc<Vec<f64>>,
    /// Its cumulative load since `base` as (free dof, value), sorted by dof, shared by its children.
    pub load: Arc<Vec<(u32, f64)>>,
    /// Band indices its children keep exact, sorted: the dofs near its tip and those of the
    /// elements holding its shaft's points (all that a step from a child may read).
    pub exact: Arc<Vec<u32>>,
    /// The kernel around the parent's tip, which every child's step reads (computed once).
    pub(crate) tip_kernel: K,
}

/// A child's cumulative load since its base: its parent's (shared) and its own step's increment,
/// merged only when the child is stored (no dense n_free vector per child).
#[derive(Debug, Clone)]
pub struct ChildLoad {
    parent: Arc<Vec<(u32, f64)>>,
    /// The step's increment as (free dof, value), ascending; empty before the step's load.
    step: Vec<(u32, f64)>,
}

impl ChildLoad {
    pub fn new(parent: Arc<Vec<(u32, f64)>>) -> Self {
        Self {
            parent,
            step: Vec::new(),
        }
    }

    /// Adds the step's load increment (its dofs ascending, as [`Rhs::entries`] gives them).
    fn add(&mut self, rhs: &Rhs) {
        self.step.extend(rhs.entries().map(|(j, v)| (j as u32, v)));
    }

    /// The cumulative load over all `n_free` free dofs (for a full field rebuilt from it).
    pub fn dense(&self, n_free: usize) -> Vec<f64> {
        let mut load = vec![0.0; n_free];
        for &(j, v) in self.parent.iter() {
            load[j as usize] = v;
        }
        for &(j, v) in &self.step {
            load[j as usize] += v;
        }
        load
    }

    /// The cumulative load as (free dof, value), sorted by dof, zeros left out: the parent's
    /// entries merged with the step's, each sum parent + step as [`dense`](Self::dense) forms it.
    pub fn merged(&self) -> Vec<(u32, f64)> {
        let (a, b) = (&self.parent[..], &self.step[..]);
        let mut out = Vec::with_capacity(a.len() + b.len());
        let (mut i, mut k) = (0, 0);
        while i < a.len() || k < b.len() {
            let e = match (a.get(i), b.get(k)) {
                (Some(&(ja, va)), Some(&(jb, vb))) if ja == jb => {
                    i += 1;
                    k += 1;
                    (ja, va + vb)
                }
                (Some(&x), Some(&(jb, _))) if x.0 < jb => {
                    i += 1;
                    x
                }
                (Some(_), Some(&y)) | (None, Some(&y)) => {
                    k += 1;
                    y
                }
                (Some(&x), None) => {
                    i += 1;
                    x
                }
                (None, None) => unreachable!(),
            };
            if e.1 != 0.0 {
                out.push(e);
            }
        }
        out
    }
}

impl BandDofs {
    pub fn len(&self) -> usize {
        self.free.len()
    }

    pub fn is_empty(&self) -> bool {
        self.free.is_empty()
    }

    /// Whether free dof `f` is in the band.
    pub fn contains(&self, f: usize) -> bool {
        self.position[f] != u32::MAX
    }

    /// Band indices of the dofs of the elements that hold `y`'s shaft points (what the shaft's
    /// world length reads); every one was near a tip expanded before, so in the band.
    fn shaft_positions<const D: usize, H: GrowingHost<D>>(&self, sim: &H, y: &H::State) -> Vec<u32> {
        let source = sim.band_source();
        let free_index = source.elasticity.map_or(&[][..], |el| el.free_index());
        sim.shaft_nodes(y)
            .into_iter()
            .flat_map(|n| D * n..D * n + D)
            .map(|g| free_index[g])
            .filter(|&f| f != usize::MAX && self.contains(f))
            .map(|f| self.position[f])
            .collect()
    }

    /// The parent of an expansion with its field exact wherever its step reads, and what its
    /// children keep exact. A child computes its increment only there (two children in three are
    /// never expanded, so the rest of the band would be work thrown away); a partial parent's
    /// pending increment is added where its children read it, and its dofs that are read but not
    /// yet exact are filled in from its load, U_d = base_d + Σ_j C_{d,j} F_j, each row summed in
    /// one order.
    pub fn prepared<const D: usize, H: GrowingHost<D>>(
        &self,
        band: &GrowingBand<D>,
        sim: &H,
        y: &H::State,
        near: &[usize],
    ) -> Result<Prepared<H::State, H::Kernel>> {
        let mut exact: Vec<u32> = near.iter().map(|&f| self.position[f]).collect();
        exact.extend(self.shaft_positions(sim, y));
        exact.sort_unstable();
        exact.dedup();
        let exact = Arc::new(exact);
        let tip_kernel = sim.tip_kernel(y);
        let Some(p) = H::partial(y) else {
            return Ok(Prepared {
                parent: y.clone(),
                base: H::displacements(y).clone(),
                load: Arc::new(Vec::new()),
                exact,
                tip_kernel,
            });
        };
        if p.band != band.id {
            return Err(invalid("state", "is a partial state of another planner band"));
        }
        // The rows the children read: exact already but for the pending increment, or to fill in.
        let (mut settle, mut fill) = (Vec::with_capacity(exact.len()), Vec::new());
        for &b in exact.iter() {
            if p.exact.binary_search(&b).is_ok() {
                &mut settle
            } else {
                &mut fill
            }
            .push(b);
        }
        let at: Vec<(u32, f64)> = p
            .load
            .iter()
            .map(|&(j, v)| (self.position[j as usize], v))
            .collect();
        // In sequence, like the children: a join of these two small sums cost more than it saved.
        let (du, filled) = (
            self.column_sums(&p.pending, &settle),
            self.column_sums(&at, &fill),
        );
        let mut u = H::displacements(y).as_ref().clone();
        for (&b, d) in settle.iter().zip(du) {
            u[self.global[b as usize]] += d;
        }
        for (&b, f) in fill.iter().zip(filled) {
            let g = self.global[b as usize];
            u[g] = p.base[g] + f;
        }
        let (base, load) = (p.base.clone(), Arc::new(p.load.clone()));
        let mut parent = y.clone();
        H::set_field(&mut parent, Arc::new(u), None);
        Ok(Prepared {
            parent,
            base,
            load,
            exact,
            tip_kernel,
        })
    }

    /// Σ_j C[r, j] v_j for each band row r of `rows` and the load `at` (band index, value): the
    /// columns of `at` read at `rows` (C is symmetric), each row summed over `at` in order.
    fn column_sums(&self, at: &[(u32, f64)], rows: &[u32]) -> Vec<f64> {
        let mut out = vec![0.0; rows.len()];
        // Four columns per pass: four independent reads in flight per row (the reads miss the
        // cache), the sums still in the order of `at`.
        let mut quads = at.chunks_exact(4);
        for q in &mut quads {
            let c: [&[f64]; 4] = std::array::from_fn(|k| &self.columns[q[k].0 as usize][..]);
            for (d, &r) in out.iter_mut().zip(rows) {
                let r = r as usize;
                *d = *d + q[0].1 * c[0][r] + q[1].1 * c[1][r] + q[2].1 * c[2][r] + q[3].1 * c[3][r];
            }
        }
        for &(j, v) in quads.remainder() {
            let col = &self.columns[j as usize];
            for (d, &r) in out.iter_mut().zip(rows) {
                *d += v * col[r as usize];
            }
        }
        out
    }

    /// A load increment over the free dofs as (band index, value); None if it touches a dof
    /// outside the band.
    fn band_entries(&self, rhs: &Rhs) -> Option<Vec<(u32, f64)>> {
        rhs.entries()
            .map(|(j, v)| self.contains(j).then(|| (self.position[j], v)))
            .collect()
    }

    /// ΔU = C_{exact,J} Δf_J added into `u` (global dofs) for the increment `at` (band index, value).
    fn add_increment(&self, u: &mut [f64], at: &[(u32, f64)], exact: &[u32]) {
        let mut du = vec![0.0; exact.len()];
        for &(j, v) in at {
            let col = &self.columns[j as usize];
            for (d, &b) in du.iter_mut().zip(exact) {
                *d += v * col[b as usize];
            }
        }
        for (&b, d) in exact.iter().zip(du) {
            u[self.global[b as usize]] += d;
        }
    }

    /// A partial state of this band brought up to date: its pending increment added to its field.
    pub fn settle<const D: usize, H: GrowingHost<D>>(&self, y: &mut H::State) {
        let Some(p) = H::partial(y) else { return };
        if p.pending.is_empty() {
            return;
        }
        let mut u = H::displacements(y).as_ref().clone();
        self.add_increment(&mut u, &p.pending, &p.exact);
        let mut settled = p.as_ref().clone();
        settled.pending.clear();
        H::set_field(y, Arc::new(u), Some(Arc::new(settled)));
    }

    /// The partial record of a child made on this band from `base` with cumulative `load`.
    fn partial<const D: usize>(
        &self,
        band: &GrowingBand<D>,
        base: &Arc<Vec<f64>>,
        load: &ChildLoad,
        exact: &Arc<Vec<u32>>,
        pending: &[(u32, f64)],
    ) -> Partial {
        Partial {
            band: band.id,
            poisson_ratio: band.poisson_ratio,
            exact: exact.clone(),
            pending: pending.to_vec(),
            base: base.clone(),
            load: load.merged(),
        }
    }
}

/// The solver of one planner child's step on a growing band from a parent prepared for it: the
/// increment on the dofs the child keeps exact is pending (added on [`BandDofs::settle`], when the
/// child is expanded; most never are); a tip that moves too far, another ν or a load off the band
/// rebuilds the full field and solves in full.
#[derive(Debug)]
pub struct GrowingSolver<'a, const D: usize, M: ElasticMesh>(OnBandOrFull<'a, ChildStep<'a, D>, M>);

/// A child's step on the band from a tip at `tip`: `load` its cumulative load since `base`,
/// `pending` the step's increment (band index, value) on `exact`.
#[derive(Debug)]
struct ChildStep<'a, const D: usize> {
    band: &'a GrowingBand<D>,
    dofs: &'a BandDofs,
    base: Arc<Vec<f64>>,
    load: ChildLoad,
    tip: [f64; D],
    exact: Arc<Vec<u32>>,
    pending: Vec<(u32, f64)>,
}

impl<'a, const D: usize, M: ElasticMesh> GrowingSolver<'a, D, M> {
    /// A child's step from `prepared` ([`BandDofs::prepared`]), whose parent's tip is at `tip`, on
    /// `band`, whose dofs `dofs` are held for the step.
    pub fn new<Y, K>(
        band: &'a GrowingBand<D>,
        dofs: &'a BandDofs,
        prepared: &Prepared<Y, K>,
        tip: [f64; D],
        source: &BandSource<'a, D, M>,
    ) -> Self {
        let child = ChildStep {
            band,
            dofs,
            base: prepared.base.clone(),
            load: ChildLoad::new(prepared.load.clone()),
            tip,
            exact: prepared.exact.clone(),
            pending: Vec::new(),
        };
        Self(OnBandOrFull::new(FullSolver::of(source.elasticity), Some(child)))
    }

    /// The partial record of the state the step made; `None` when it solved in full.
    pub fn partial(&self) -> Option<Partial> {
        let c = self.0.on_band.as_ref()?;
        Some(c.dofs.partial(c.band, &c.base, &c.load, &c.exact, &c.pending))
    }

    /// U = base + K̂(ν_band)⁻¹ load over the whole mesh; full solves from now on.
    fn fall_back(&mut self) -> Result<Vec<f64>> {
        let c = self.0.leave()?;
        let load = c.load.dense(self.0.full.n_free());
        self.0.full.rebuild(c.band.poisson_ratio(), load, &c.base)
    }
}

impl<const D: usize, M: ElasticMesh> TissueSolver<D> for GrowingSolver<'_, D, M> {
    fn field_for(&mut self, tip: [f64; D], nu: f64) -> Result<Option<Vec<f64>>> {
        match &self.0.on_band {
            Some(c)
                if !(length::<D>(std::array::from_fn(|k| tip[k] - c.tip[k])) <= c.band.max_move()
                    && nu == c.band.poisson_ratio()) =>
            {
                self.fall_back().map(Some)
            }
            _ => Ok(None),
        }
    }

    /// On the band C_{dofs,J} Δf_J; one solve when a dof or the load is outside it.
    fn probe(&self, rhs: &Rhs, nu: f64, dofs: &[usize]) -> Result<Vec<f64>> {
        if let Some(c) = self.0.on_band.as_ref().filter(|c| nu == c.band.poisson_ratio()) {
            if let Some(at) = c.dofs.band_entries(rhs) {
                let sums = |on: &[u32]| c.dofs.column_sums(&at, on);
                if let Some(du) = probe_on_band(self.0.full.free_index(), &c.dofs.position, dofs, sums) {
                    return Ok(du);
                }
            }
        }
        self.0.full.solve_at(rhs, nu, dofs)
    }

    /// Keeps the increment pending (U unchanged: `None`) while on the band.
    fn apply(&mut self, u: &[f64], rhs: Rhs, nu: f64) -> Result<Option<Vec<f64>>> {
        let Some(c) = &mut self.0.on_band else {
            return self.0.full.rebuild(nu, rhs.values, u).map(Some);
        };
        c.load.add(&rhs);
        if nu == c.band.poisson_ratio() {
            if let Some(at) = c.dofs.band_entries(&rhs) {
                c.pending = at;
                return Ok(None);
            }
        }
        self.fall_back().map(Some)
    }

    fn fell_back(&self) -> bool {
        self.0.fell_back()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_childs_merged_load_is_its_dense_load_without_zeros() {
        // The parent's load and a step that cancels one entry, adds one and changes one.
        let parent = Arc::new(vec![(1, 1.0), (3, 2.0), (5, -1.0), (7, 0.25)]);
        let mut load = ChildLoad::new(parent);
        let mut values = vec![0.0; 9];
        let touched = vec![0, 3, 4, 5, 8];
        for (j, v) in [(0, 0.0), (3, -2.0), (4, 0.5), (5, 1.5), (8, -3.0)] {
            values[j] = v;
        }
        load.add(&Rhs { values, touched });
        let dense = load.dense(9);
        let expected: Vec<(u32, f64)> = dense
            .iter()
            .enumerate()
            .filter(|(_, &v)| v != 0.0)
            .map(|(j, &v)| (j as u32, v))
            .collect();
        assert_eq!(load.merged(), expected);
        assert_eq!(expected, vec![(1, 1.0), (4, 0.5), (5, 0.5), (7, 0.25), (8, -3.0)]);
    }
}
