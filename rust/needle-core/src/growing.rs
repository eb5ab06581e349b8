//! The planner's condensed tissue (DESIGN §11): a band that grows with the explored region.
//!
//! A planner's tree spans the tissue, so no band around one plan serves it. Instead the band S
//! starts empty and, before a node is expanded, takes in the free dofs of the nodes within reach of
//! that node's tip (what its step reads: the kernel and the cut's look-ahead), each with its
//! compliance column K̂(ν)⁻¹ e_j solved once and shared by every node of every tree. A child's
//! increment is then ΔU = C_{E,J} Δf_J on the dofs E it keeps exact: those near its parent's tip
//! and those its shaft's points read, not the whole band (two children in three are never
//! expanded). A state made this way (a *partial* state) carries its cumulative load, so that the
//! dofs it reads but does not hold exactly are filled in (U_d = base_d + Σ_j C_{d,j} F_j) before
//! it is expanded, and its whole field can be rebuilt with one solve for anything else. The band
//! grows only between expansions, never during the parallel stepping of one, so results do not
//! depend on the thread count; and when it would exceed its memory bound it stops growing and the
//! nodes it does not cover are expanded with full steps (exact either way).

use crate::error::{invalid, CoreError, Result};
use crate::loads::Rhs;
use crate::mesh::{sub, Vec2};
use crate::sim::Simulator;
use crate::state::{Partial, State};
use rayon::prelude::*;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, RwLock, RwLockReadGuard};

static NEXT_ID: AtomicU64 = AtomicU64::new(1);

/// Columns solved together when the band grows.
const BLOCK: usize = 16;

/// |q − p| <= r without a square root.
fn within(q: Vec2, p: Vec2, r: f64) -> bool {
    let d = sub(q, p);
    d[0] * d[0] + d[1] * d[1] <= r * r
}

/// The growing band of one simulator for the nominal ν.
#[derive(Debug)]
pub struct GrowingBand {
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
    /// Band index → global dof (2·node + component).
    global: Vec<usize>,
    /// Free dof → band index, `u32::MAX` outside the band.
    position: Vec<u32>,
    /// `columns[b][a]` = C[S_a, S_b], each column as long as the band.
    columns: Vec<Vec<f64>>,
}

impl GrowingBand {
    /// An empty band for `sim`'s nominal ν, bounded to `max_bytes` of compliance.
    pub fn new(sim: &Simulator, max_bytes: usize) -> Result<Self> {
        let el = sim.elasticity().ok_or_else(|| invalid("band", "rigid tissue has no compliance to condense"))?;
        let nd = &sim.config().needle;
        let max_move = 2.0 * nd.insertion_max;
        Ok(Self {
            id: NEXT_ID.fetch_add(1, Ordering::Relaxed),
            sim_id: sim.id(),
            poisson_ratio: sim.config().nominal.poisson_ratio,
            // The kernel and two element sizes around the new tip (Band's reach), which lies within
            // max_move of the old one, and a further insertion for the cut's fixed-point iterates.
            radius: nd.kernel_radius + 2.0 * sim.max_circumradius + max_move + nd.insertion_max,
            max_move,
            max_bytes,
            dofs: RwLock::new(BandDofs { position: vec![u32::MAX; el.n_free()], ..BandDofs::default() }),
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

    pub fn check_simulator(&self, sim: &Simulator) -> Result<()> {
        if self.sim_id != sim.id() {
            return Err(invalid("band", "was set up for a different simulator"));
        }
        Ok(())
    }

    /// Takes in the free dofs of the nodes within `radius` of `tip` (material frame), solving their
    /// columns (in parallel, each solve sequential and so the same whichever thread runs it), and
    /// returns the free dofs near `tip` (what a step from there reads and [`BandDofs::prepared`]
    /// fills in). None when taking them in would exceed the memory bound: the band is left as it was.
    pub fn cover(&self, sim: &Simulator, tip: Vec2) -> Result<Option<Vec<usize>>> {
        self.check_simulator(sim)?;
        let el = sim.elasticity().ok_or_else(|| invalid("band", "rigid tissue has no compliance to condense"))?;
        let free_index = el.free_index();
        let near: Vec<(usize, usize)> = sim
            .mesh()
            .nodes
            .iter()
            .enumerate()
            .filter(|(_, &q)| within(q, tip, self.radius))
            .flat_map(|(i, _)| (2 * i..2 * i + 2).map(|g| (free_index[g], g)))
            .filter(|&(f, _)| f != usize::MAX)
            .collect();
        let new: Vec<(usize, usize)> = {
            let dofs = self.read();
            near.iter().copied().filter(|&(f, _)| dofs.position[f] == u32::MAX).collect()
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
        // Blocks of the new dofs in their (deterministic) order: the same solves whatever the
        // thread count.
        let solved: Vec<Vec<f64>> = new
            .par_chunks(BLOCK)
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
            return Err(CoreError::Numerical("growing band compliance is not finite".into()));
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
            col.extend(solved.iter().map(|x| x[fb]));
        }
        for x in &solved {
            columns.push(free.iter().map(|&fa| x[fa]).collect());
        }
        debug_assert_eq!(columns.len(), old + solved.len());
        Ok(Some(near))
    }
}

/// A parent made ready for an expansion on the band ([`BandDofs::prepared`]).
#[derive(Debug)]
pub struct Prepared {
    /// The parent with its field exact wherever the step reads (not itself partial).
    pub parent: State,
    pub base: Arc<Vec<f64>>,
    /// Its cumulative load since `base`, over the free dofs.
    pub load: Vec<f64>,
    /// Band indices its children keep exact, sorted: the dofs near its tip and those of the
    /// elements holding its shaft's points (all that a step from a child may read).
    pub exact: Arc<Vec<u32>>,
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
    fn shaft_positions(&self, sim: &Simulator, y: &State) -> Vec<u32> {
        let free_index = sim.elasticity().map_or(&[][..], |el| el.free_index());
        let mesh = sim.mesh();
        y.shaft
            .iter()
            .filter(|p| p.inside())
            .flat_map(|p| mesh.triangles[p.element as usize])
            .flat_map(|n| [2 * n, 2 * n + 1])
            .map(|g| free_index[g])
            .filter(|&f| f != usize::MAX && self.contains(f))
            .map(|f| self.position[f])
            .collect()
    }

    /// The parent of an expansion with its field exact wherever its step reads, and what its
    /// children keep exact. A child computes its increment only there (two children in three are
    /// never expanded, so the rest of the band would be work thrown away); a partial parent's
    /// dofs that are read but not yet exact are filled in from its load,
    /// U_d = base_d + Σ_j C_{d,j} F_j.
    pub fn prepared(&self, band: &GrowingBand, sim: &Simulator, y: &State, near: &[usize]) -> Result<Prepared> {
        let n_free = sim.elasticity().map_or(0, |el| el.n_free());
        let mut exact: Vec<u32> = near.iter().map(|&f| self.position[f]).collect();
        exact.extend(self.shaft_positions(sim, y));
        exact.sort_unstable();
        exact.dedup();
        let exact = Arc::new(exact);
        let Some(p) = &y.partial else {
            return Ok(Prepared { parent: y.clone(), base: y.displacements.clone(), load: vec![0.0; n_free], exact });
        };
        if p.band != band.id {
            return Err(invalid("state", "is a partial state of another planner band"));
        }
        let mut load = vec![0.0; n_free];
        let mut at = Vec::with_capacity(p.load.len());
        for &(j, v) in &p.load {
            load[j as usize] = v;
            at.push((self.position[j as usize] as usize, v));
        }
        // In band order: each column below is then read front to back.
        at.sort_unstable_by_key(|&(a, _)| a);
        let mut u = y.displacements.as_ref().clone();
        self.add_increment(&mut u, &p.pending, &p.exact);
        for &b in exact.iter().filter(|b| p.exact.binary_search(b).is_err()) {
            let (col, g) = (&self.columns[b as usize], self.global[b as usize]);
            u[g] = p.base[g] + at.iter().map(|&(a, v)| col[a] * v).sum::<f64>();
        }
        let mut parent = y.clone();
        parent.displacements = Arc::new(u);
        parent.partial = None;
        Ok(Prepared { parent, base: p.base.clone(), load, exact })
    }

    /// A load increment over the free dofs as (band index, value); None if it touches a dof
    /// outside the band.
    pub(crate) fn band_entries(&self, rhs: &Rhs) -> Option<Vec<(u32, f64)>> {
        rhs.entries().map(|(j, v)| self.contains(j).then(|| (self.position[j], v))).collect()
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
    pub fn settle(&self, y: &mut State) {
        let Some(p) = &y.partial else { return };
        if p.pending.is_empty() {
            return;
        }
        let mut u = y.displacements.as_ref().clone();
        self.add_increment(&mut u, &p.pending, &p.exact);
        y.displacements = Arc::new(u);
        let mut settled = p.as_ref().clone();
        settled.pending.clear();
        y.partial = Some(Arc::new(settled));
    }

    /// The partial record of a child made on this band from `base` with cumulative `load`.
    pub(crate) fn partial(&self, band: &GrowingBand, base: &Arc<Vec<f64>>, load: &[f64], exact: &Arc<Vec<u32>>, pending: &[(u32, f64)]) -> Partial {
        Partial {
            band: band.id,
            poisson_ratio: band.poisson_ratio,
            exact: exact.clone(),
            pending: pending.to_vec(),
            base: base.clone(),
            load: load.iter().enumerate().filter(|(_, &v)| v != 0.0).map(|(j, &v)| (j as u32, v)).collect(),
        }
    }

    /// Free dof → band index (`u32::MAX` outside the band).
    pub(crate) fn position_map(&self) -> &[u32] {
        &self.position
    }

    /// Σ_j C[r, j] v_j for each band row `r` of `rows` (`u32::MAX`: a fixed dof, 0) and the
    /// increment `at` (band index, value): the implicit cut's probe.
    pub(crate) fn increment_at(&self, at: &[(u32, f64)], rows: &[u32]) -> Vec<f64> {
        let mut du = vec![0.0; rows.len()];
        for &(j, v) in at {
            let col = &self.columns[j as usize];
            for (d, &r) in du.iter_mut().zip(rows) {
                if r != u32::MAX {
                    *d += v * col[r as usize];
                }
            }
        }
        du
    }
}
