//! How a trajectory's steps solve the tissue for their displacement increments (model §4 step 6,
//! §11): the seam between the needle's step and the tissue's linear elasticity.
//!
//! A step evaluates a load increment Δf (scaled by 1/E) over the free dofs and needs
//! ΔU = K̂(ν)⁻¹ Δf: read at a few dofs for the implicit cut's probe, added to U for the new state.
//! [`FullSolver`] does one pre-factored sparse solve per step; the condensed bands
//! (`condensed::CondensedSolver`, `growing::GrowingSolver`) answer from a compliance C_SS on the
//! dofs S near the needle while the trajectory stays there, and rebuild the full field once when it
//! leaves. The trait speaks of dofs and sparse loads only; the tip position it is told is a point of
//! the tissue's material frame in `D` dimensions, so a 3-D tissue implements it as `TissueSolver<3>`.

use crate::error::{invalid, CoreError, Result};
use crate::fem::{ElasticMesh, Elasticity};
use crate::loads::Rhs;
use crate::mesh::Mesh;
use crate::tissue::Tissue;

/// One trajectory's solve of K̂(ν) ΔU = Δf (Δf scaled by 1/E, mm of displacement), D the
/// dimension of the tissue's material frame.
pub trait TissueSolver<const D: usize = 2> {
    /// Before a step reads U near the tip at `tip` (material frame, mm) with Poisson ratio `nu`:
    /// `None` if the trajectory's field serves there, else the field rebuilt exact at every dof
    /// (the solver continues with full solves).
    fn field_for(&mut self, tip: [f64; D], nu: f64) -> Result<Option<Vec<f64>>>;

    /// ΔU = K̂(ν)⁻¹ Δf read at the global dofs `dofs` (0 at fixed ones), the trajectory left as it
    /// was: the implicit cut's probe.
    fn probe(&self, rhs: &Rhs, nu: f64, dofs: &[usize]) -> Result<Vec<f64>>;

    /// U + ΔU at every dof for the field `u`; `None` where the increment stays pending (a growing
    /// band's child, whose partial record holds it) and U is unchanged.
    fn apply(&mut self, u: &[f64], rhs: Rhs, nu: f64) -> Result<Option<Vec<f64>>>;

    /// Whether the trajectory left its band and continued with full solves.
    fn fell_back(&self) -> bool;
}

/// One sparse solve with the cached factor of K̂(ν) per step: exact everywhere, the reference
/// the condensed solvers equal to round-off. Holds no elasticity in rigid tissue, where no step
/// solves.
#[derive(Debug)]
pub struct FullSolver<'a, M: ElasticMesh = Mesh> {
    elasticity: Option<&'a Elasticity<M>>,
}

// Derived, these would ask M: Clone; the solver holds a reference only.
impl<M: ElasticMesh> Clone for FullSolver<'_, M> {
    fn clone(&self) -> Self {
        *self
    }
}

impl<M: ElasticMesh> Copy for FullSolver<'_, M> {}

impl<'a> FullSolver<'a> {
    pub fn new(tissue: &'a Tissue) -> Self {
        Self::of(tissue.elasticity())
    }
}

impl<'a, M: ElasticMesh> FullSolver<'a, M> {
    /// The full solve of an elasticity operator (`None`: rigid tissue).
    pub fn of(elasticity: Option<&'a Elasticity<M>>) -> Self {
        Self { elasticity }
    }

    fn elasticity(&self) -> Result<&'a Elasticity<M>> {
        self.elasticity
            .ok_or_else(|| invalid("tissue", "rigid tissue has no elasticity to solve"))
    }

    /// `base` + K̂(ν)⁻¹ `load` at every dof: a condensed trajectory's field rebuilt.
    pub(crate) fn rebuild(&self, nu: f64, load: Vec<f64>, base: &[f64]) -> Result<Vec<f64>> {
        self.elasticity()?.add_solution(nu, load, base)
    }

    /// Free dofs, 0 in rigid tissue.
    pub(crate) fn n_free(&self) -> usize {
        self.elasticity.map_or(0, Elasticity::n_free)
    }

    /// Global dof → free dof (`usize::MAX` for fixed dofs); empty in rigid tissue.
    pub(crate) fn free_index(&self) -> &'a [usize] {
        self.elasticity.map_or(&[], Elasticity::free_index)
    }

    /// [`TissueSolver::probe`] with one solve.
    pub(crate) fn solve_at(&self, rhs: &Rhs, nu: f64, dofs: &[usize]) -> Result<Vec<f64>> {
        let el = self.elasticity()?;
        let free = el.free_index();
        let mut x = rhs.values.clone();
        el.solve_free_in_place(nu, &mut x)?;
        Ok(dofs
            .iter()
            .map(|&g| if free[g] == usize::MAX { 0.0 } else { x[free[g]] })
            .collect())
    }
}

impl<const D: usize, M: ElasticMesh> TissueSolver<D> for FullSolver<'_, M> {
    fn field_for(&mut self, _tip: [f64; D], _nu: f64) -> Result<Option<Vec<f64>>> {
        Ok(None)
    }

    fn probe(&self, rhs: &Rhs, nu: f64, dofs: &[usize]) -> Result<Vec<f64>> {
        self.solve_at(rhs, nu, dofs)
    }

    fn apply(&mut self, u: &[f64], rhs: Rhs, nu: f64) -> Result<Option<Vec<f64>>> {
        self.rebuild(nu, rhs.values, u).map(Some)
    }

    fn fell_back(&self) -> bool {
        false
    }
}

/// What a condensed solver holds: the full solve it falls back to, its band's record `B` while
/// the trajectory stays on the band (`None` once it solves in full), and whether it left.
#[derive(Debug)]
pub(crate) struct OnBandOrFull<'a, B, M: ElasticMesh = Mesh> {
    pub(crate) full: FullSolver<'a, M>,
    pub(crate) on_band: Option<B>,
    fell_back: bool,
}

impl<'a, B, M: ElasticMesh> OnBandOrFull<'a, B, M> {
    pub(crate) fn new(full: FullSolver<'a, M>, on_band: Option<B>) -> Self {
        Self {
            full,
            on_band,
            fell_back: false,
        }
    }

    /// Leaves the band, handing back its record for the full field to be rebuilt from: full solves
    /// from now on.
    pub(crate) fn leave(&mut self) -> Result<B> {
        let b = self
            .on_band
            .take()
            .ok_or_else(|| CoreError::Numerical("no condensed field to rebuild".into()))?;
        self.fell_back = true;
        Ok(b)
    }

    pub(crate) fn fell_back(&self) -> bool {
        self.fell_back
    }
}

/// A probe on a band's compliance: ΔU at the global dofs `dofs` from `sums(rows)`, the band rows'
/// values Σ_j C[r, j] Δf_j (`position` maps a free dof to its band row, `u32::MAX` off the band).
/// `None` when a free dof of `dofs` lies off the band; a fixed dof reads 0.
pub(crate) fn probe_on_band(
    free: &[usize],
    position: &[u32],
    dofs: &[usize],
    sums: impl FnOnce(&[u32]) -> Vec<f64>,
) -> Option<Vec<f64>> {
    let rows: Vec<u32> = dofs
        .iter()
        .map(|&g| {
            if free[g] == usize::MAX {
                Some(u32::MAX)
            } else {
                Some(position[free[g]]).filter(|&b| b != u32::MAX)
            }
        })
        .collect::<Option<_>>()?;
    let on: Vec<u32> = rows.iter().copied().filter(|&r| r != u32::MAX).collect();
    let mut values = sums(&on).into_iter();
    Some(
        rows.iter()
            .map(|&r| {
                if r == u32::MAX {
                    0.0
                } else {
                    values.next().unwrap_or(0.0)
                }
            })
            .collect(),
    )
}
