//! Condensed tissue along a plan (model §11): below the sparse-solve floor.
//!
//! K̂(ν) is fixed for a given ν and E only scales it; a step's load increment Δf is nonzero only
//! near the tip, and a step reads U only near the shaft. So for work along one plan only the
//! compliance between the dofs near the plan matters: with S the free dofs of the nodes within a
//! band around the nominal shaft,
//!
//! ```text
//! C_SS = (K̂(ν)⁻¹)[S, S],    ΔU_S = C_{S,J} Δf_J    (J ⊂ S, the dofs Δf touches),
//! ```
//!
//! exactly the full step restricted to S (static condensation). A trajectory solved this way
//! ([`CondensedSolver`]) keeps the displacement field exact on S only, with the cumulative load
//! since its start; when it would read outside the band (a tip further than the band's margin from
//! the nominal shaft, another ν, a load outside S) it rebuilds the full field with one solve,
//! U = U_0 + K̂⁻¹ F, and continues with full steps ([`TissueSolver::fell_back`]). The band is the
//! same in the plane and in space (`D` = 2 or 3, model §14): only the nodes and their dofs per node
//! differ, which each simulator hands over as a [`BandSource`].

use crate::error::{invalid, CoreError, Result};
use crate::fem::{ElasticMesh, Elasticity};
use crate::loads::Rhs;
use crate::mesh::{norm, Mesh};
use crate::sim::Simulator;
use crate::sim3::Simulator3;
use crate::solver::{probe_on_band, FullSolver, OnBandOrFull, TissueSolver};
use crate::tet::TetMesh;
use rayon::prelude::*;
use std::sync::Arc;

/// Columns solved together when the compliance is set up (128 in 3-D measured no faster).
const BLOCK: usize = 32;

/// What a band needs of its simulator: the tissue's operator and nodes (material frame, `D`
/// coordinates and dofs per node) and how far a step reads beyond its tip.
#[derive(Debug)]
pub struct BandSource<'a, const D: usize, M: ElasticMesh> {
    pub id: u64,
    /// `None` in rigid tissue.
    pub elasticity: Option<&'a Elasticity<M>>,
    pub nodes: &'a [[f64; D]],
    pub kernel_radius: f64,
    /// Largest centroid-to-vertex distance of an element, mm.
    pub circumradius: f64,
    pub insertion_max: f64,
    /// The nominal ν, whose compliance a growing band holds.
    pub poisson_ratio: f64,
}

/// A simulator whose trajectories can step on a band.
pub trait BandSimulator<const D: usize> {
    type Mesh: ElasticMesh;
    fn band_source(&self) -> BandSource<'_, D, Self::Mesh>;
}

impl BandSimulator<2> for Simulator {
    type Mesh = Mesh;
    fn band_source(&self) -> BandSource<'_, 2, Mesh> {
        let nd = &self.config().needle;
        BandSource {
            id: self.id(),
            elasticity: self.elasticity(),
            nodes: &self.mesh().nodes,
            kernel_radius: nd.kernel_radius,
            circumradius: self.tissue().max_circumradius(),
            insertion_max: nd.insertion_max,
            poisson_ratio: self.config().nominal.poisson_ratio,
        }
    }
}

impl BandSimulator<3> for Simulator3 {
    type Mesh = TetMesh;
    fn band_source(&self) -> BandSource<'_, 3, TetMesh> {
        let nd = &self.config().needle;
        BandSource {
            id: self.id(),
            elasticity: self.tissue().elasticity(),
            nodes: &self.tissue().mesh().nodes,
            kernel_radius: nd.kernel_radius,
            circumradius: self.tissue().max_circumradius(),
            insertion_max: nd.insertion_max,
            poisson_ratio: self.config().nominal.common.poisson_ratio,
        }
    }
}

/// The dofs near a plan and their compliance C_SS for one ν.
#[derive(Debug)]
pub struct Band<const D: usize = 2> {
    sim_id: u64,
    poisson_ratio: f64,
    /// The nominal shaft (material frame) the band surrounds.
    path: Vec<[f64; D]>,
    /// How far a trajectory's tip may stray from `path` before it leaves the band, mm.
    margin: f64,
    /// Distance from `path` within which nodes belong to the band, mm.
    radius: f64,
    /// Global dof (D·node + component) and free-dof index of each band dof, in band order.
    global: Vec<usize>,
    /// Free-dof index → band index, `u32::MAX` outside the band.
    position: Vec<u32>,
    /// C_SS, column-major |S| × |S|.
    compliance: Vec<f64>,
}

/// |v|; in the plane as `mesh::norm` (hypot), so 2-D bands are what they were.
pub(crate) fn length<const D: usize>(v: [f64; D]) -> f64 {
    match v.as_slice() {
        &[x, y] => norm([x, y]),
        _ => v.iter().map(|x| x * x).sum::<f64>().sqrt(),
    }
}

fn minus<const D: usize>(a: [f64; D], b: [f64; D]) -> [f64; D] {
    std::array::from_fn(|c| a[c] - b[c])
}

/// Σ a_c b_c summed in component order.
fn dot<const D: usize>(a: [f64; D], b: [f64; D]) -> f64 {
    (1..D).fold(a[0] * b[0], |s, c| s + a[c] * b[c])
}

/// Distance from `p` to the polyline `path`.
fn distance_to_path<const D: usize>(path: &[[f64; D]], p: [f64; D]) -> f64 {
    if path.len() == 1 {
        return length(minus(p, path[0]));
    }
    path.windows(2)
        .map(|w| {
            let (a, d) = (w[0], minus(w[1], w[0]));
            let len2 = dot(d, d);
            let t = if len2 > 0.0 {
                (dot(minus(p, a), d) / len2).clamp(0.0, 1.0)
            } else {
                0.0
            };
            length(minus(p, std::array::from_fn(|c| a[c] + t * d[c])))
        })
        .fold(f64::INFINITY, f64::min)
}

impl<const D: usize> Band<D> {
    /// The band of width `margin` around `path` (the nominal shaft, material frame) for Poisson
    /// ratio `poisson_ratio`, plus the nodes near `extra` points an observation reads (the target
    /// centre for the world sensor). Its node radius adds to `margin` the farther of what a step
    /// reads beyond a covered tip: the kernel (r_c and two element sizes) around the new tip, or the
    /// element around an iterate of the cut's fixed point, at most 2 δ_max ahead of the old tip
    /// (both tips are covered, so the two never add up).
    pub fn new<S: BandSimulator<D>>(
        sim: &S,
        path: &[[f64; D]],
        extra: &[[f64; D]],
        margin: f64,
        poisson_ratio: f64,
    ) -> Result<Self> {
        let src = sim.band_source();
        let el = src
            .elasticity
            .ok_or_else(|| invalid("band", "rigid tissue has no compliance to condense"))?;
        if !(margin.is_finite() && margin > 0.0) {
            return Err(invalid(
                "band_width",
                format!("must be a finite number > 0 mm, got {margin}"),
            ));
        }
        if path.is_empty() || path.iter().flatten().any(|v| !v.is_finite()) {
            return Err(invalid("band.path", "needs at least one finite point"));
        }
        let circumradius = src.circumradius;
        let reach = src.kernel_radius + 2.0 * circumradius;
        let radius = margin + reach.max(2.0 * src.insertion_max + 2.0 * circumradius);
        let near = |q: [f64; D]| {
            distance_to_path(path, q) <= radius || extra.iter().any(|e| length(minus(q, *e)) <= reach)
        };
        let free = el.free_index();
        let mut global = Vec::new();
        for (i, &q) in src.nodes.iter().enumerate() {
            if near(q) {
                global.extend((D * i..D * i + D).filter(|&g| free[g] != usize::MAX));
            }
        }
        let mut position = vec![u32::MAX; el.n_free()];
        for (b, &g) in global.iter().enumerate() {
            position[free[g]] = b as u32;
        }
        let compliance = compliance(
            el,
            poisson_ratio,
            &global.iter().map(|&g| free[g]).collect::<Vec<_>>(),
        )?;
        Ok(Self {
            sim_id: src.id,
            poisson_ratio,
            path: path.to_vec(),
            margin,
            radius,
            global,
            position,
            compliance,
        })
    }

    /// The global dofs (D·node + component) of the band, in band order.
    pub fn dofs(&self) -> &[usize] {
        &self.global
    }

    /// Number of band dofs |S|.
    pub fn len(&self) -> usize {
        self.global.len()
    }

    pub fn is_empty(&self) -> bool {
        self.global.is_empty()
    }

    /// Approximate bytes of the compliance and the index maps.
    pub fn nbytes(&self) -> usize {
        8 * self.compliance.len() + 8 * self.global.len() + 4 * self.position.len()
    }

    pub fn margin(&self) -> f64 {
        self.margin
    }

    pub fn radius(&self) -> f64 {
        self.radius
    }

    pub fn poisson_ratio(&self) -> f64 {
        self.poisson_ratio
    }

    /// Nodes in the band (a free node has all its dofs in it).
    pub fn n_nodes(&self) -> usize {
        self.global.len() / D
    }

    /// Rejects a band set up for another simulator.
    pub fn check_simulator<S: BandSimulator<D>>(&self, sim: &S) -> Result<()> {
        if self.sim_id != sim.band_source().id {
            return Err(invalid("band", "was set up for a different simulator"));
        }
        Ok(())
    }

    /// Whether a tip at `p` (material frame) reads only band dofs in its step.
    pub fn covers(&self, p: [f64; D]) -> bool {
        distance_to_path(&self.path, p) <= self.margin
    }

    /// A load increment as (band index, value); None if it touches a dof outside the band.
    fn band_entries(&self, rhs: &Rhs) -> Option<Vec<(u32, f64)>> {
        rhs.entries()
            .map(|(j, v)| Some((self.position[j], v)).filter(|&(b, _)| b != u32::MAX))
            .collect()
    }

    /// Σ_j C[r, j] v_j for each band row `r` of `rows` and the increment `at` (band index, value).
    fn column_sums(&self, at: &[(u32, f64)], rows: &[u32]) -> Vec<f64> {
        let n = self.len();
        let mut du = vec![0.0; rows.len()];
        for &(j, v) in at {
            let col = &self.compliance[j as usize * n..(j as usize + 1) * n];
            for (d, &r) in du.iter_mut().zip(rows) {
                *d += v * col[r as usize];
            }
        }
        du
    }

    /// ΔU_S = C_{S,J} Δf_J for a load increment over the free dofs; None if Δf touches a dof
    /// outside the band.
    fn increment(&self, rhs: &Rhs) -> Option<Vec<f64>> {
        let n = self.len();
        let mut du = vec![0.0; n];
        for (j, v) in rhs.entries() {
            let b = self.position[j];
            if b == u32::MAX {
                return None;
            }
            let col = &self.compliance[b as usize * n..(b as usize + 1) * n];
            for (d, c) in du.iter_mut().zip(col) {
                *d += v * c;
            }
        }
        Some(du)
    }
}

/// C_SS: the band rows of K̂(ν)⁻¹ e_j for every band column j, solved in blocks of columns in
/// parallel (each solve sequential, as everywhere inside rayon loops).
fn compliance<M: ElasticMesh>(el: &Elasticity<M>, nu: f64, band_free: &[usize]) -> Result<Vec<f64>> {
    let (n, n_free) = (band_free.len(), el.n_free());
    let blocks: Vec<Vec<f64>> = band_free
        .par_chunks(BLOCK)
        .map(|cols| {
            let mut x = vec![0.0; n_free * cols.len()];
            for (k, &j) in cols.iter().enumerate() {
                x[k * n_free + j] = 1.0;
            }
            el.solve_free_columns_in_place(nu, &mut x, cols.len())?;
            let mut out = Vec::with_capacity(n * cols.len());
            for k in 0..cols.len() {
                out.extend(band_free.iter().map(|&i| x[k * n_free + i]));
            }
            Ok(out)
        })
        .collect::<Result<_>>()?;
    let c: Vec<f64> = blocks.into_iter().flatten().collect();
    if c.iter().any(|v| !v.is_finite()) {
        return Err(CoreError::Numerical("band compliance is not finite".into()));
    }
    Ok(c)
}

/// A trajectory's solver on a plan's band (model §11): condensed while its tip stays within the
/// band's margin at the band's ν, full solves once it leaves (or throughout, without a band).
#[derive(Debug)]
pub struct CondensedSolver<'a, const D: usize = 2, M: ElasticMesh = Mesh>(OnBandOrFull<'a, OnBand<'a, D>, M>);

/// U exact on the band: U = base + K̂⁻¹ load there; `load` the cumulative scaled load since
/// `base`, a full field valid everywhere.
#[derive(Debug)]
struct OnBand<'a, const D: usize> {
    band: &'a Band<D>,
    base: Arc<Vec<f64>>,
    load: Vec<f64>,
}

impl<'a, const D: usize, M: ElasticMesh> CondensedSolver<'a, D, M> {
    /// Steps condensed on `band` (full ones without a band) from a state whose displacement field
    /// `base` is exact everywhere.
    pub fn new<S: BandSimulator<D, Mesh = M>>(
        band: Option<&'a Band<D>>,
        sim: &'a S,
        base: Arc<Vec<f64>>,
    ) -> Result<Self> {
        let full = FullSolver::of(sim.band_source().elasticity);
        let on_band = match band {
            Some(band) => {
                band.check_simulator(sim)?;
                Some(OnBand {
                    band,
                    base,
                    load: vec![0.0; full.n_free()],
                })
            }
            None => None,
        };
        Ok(Self(OnBandOrFull::new(full, on_band)))
    }

    /// U = base + K̂(ν_band)⁻¹ load over the whole mesh; full steps from now on.
    fn fall_back(&mut self) -> Result<Vec<f64>> {
        let OnBand { band, base, load } = self.0.leave()?;
        self.0.full.rebuild(band.poisson_ratio, load, &base)
    }
}

impl<const D: usize, M: ElasticMesh> TissueSolver<D> for CondensedSolver<'_, D, M> {
    fn field_for(&mut self, tip: [f64; D], nu: f64) -> Result<Option<Vec<f64>>> {
        match &self.0.on_band {
            Some(b) if !(b.band.covers(tip) && nu == b.band.poisson_ratio) => self.fall_back().map(Some),
            _ => Ok(None),
        }
    }

    /// On the band C_{dofs,J} Δf_J; one solve when a dof or the load is outside it.
    fn probe(&self, rhs: &Rhs, nu: f64, dofs: &[usize]) -> Result<Vec<f64>> {
        if let Some(OnBand { band, .. }) = &self.0.on_band {
            if nu == band.poisson_ratio {
                if let Some(at) = band.band_entries(rhs) {
                    let sums = |on: &[u32]| band.column_sums(&at, on);
                    if let Some(du) = probe_on_band(self.0.full.free_index(), &band.position, dofs, sums) {
                        return Ok(du);
                    }
                }
            }
        }
        self.0.full.solve_at(rhs, nu, dofs)
    }

    fn apply(&mut self, u: &[f64], rhs: Rhs, nu: f64) -> Result<Option<Vec<f64>>> {
        let Some(OnBand { band, load, .. }) = &mut self.0.on_band else {
            return self.0.full.rebuild(nu, rhs.values, u).map(Some);
        };
        rhs.touched.iter().for_each(|&j| load[j] += rhs.values[j]);
        if nu == band.poisson_ratio {
            if let Some(du) = band.increment(&rhs) {
                let mut new_u = u.to_vec();
                for (&g, d) in band.global.iter().zip(du) {
                    new_u[g] += d;
                }
                return Ok(Some(new_u));
            }
        }
        self.fall_back().map(Some)
    }

    fn fell_back(&self) -> bool {
        self.0.fell_back()
    }
}
