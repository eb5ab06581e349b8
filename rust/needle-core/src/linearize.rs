//! Finite-difference linearisation of the simulator around a plan (model §5).
//!
//! Stage t = 1 … T maps x_{t−1} to x_t = f(x_{t−1}, u_{t−1}, s). One-step central differences give
//! A_t = ∂f/∂x, B_t = ∂f/∂u and V_t = ∂f/∂s_a from the stored state y*_{t−1}; the persistent
//! parameters s_p = (ln E, ν, ln μ_f, ln F_c) act through the deformation accumulated over the
//! whole insertion, so their sensitivities Φ_t = ∂x_t/∂s_p come from whole perturbed rollouts and
//! S_t = Φ_t − A_t Φ_{t−1}. Stages and rollouts run in parallel (rayon); each is deterministic, so
//! the result does not depend on the thread count.
//!
//! The world sensor's image of the tip, φ(P_tip) = P_tip + U(P_tip), depends on the deformation U,
//! which the reduced state does not carry: U was shaped by the whole shaft, so a deviation the
//! dynamics produced (the shaft moved since the stage the actuation error acted) changes z
//! differently from the same deviation of the tip alone (the one-step H). For that sensor the
//! linearisation also returns the whole-rollout responses Γ_t = ∂x_t/∂w and Ω_t = ∂z_t/∂w to every
//! noise source w (the initial reduced state and each stage's actuation errors), from which the
//! design fits the observation model the noise actually produces (needle_py.design).

use crate::condensed::{Band, CondensedSolver};
use crate::error::{invalid, CoreError, Result};
use crate::observation::Sensor;
use crate::params::{Parameters, N_ACTUATION as N_A, N_PERSISTENT as N_P};
use crate::sim::{Simulator, Trajectory};
use crate::state::State;
use nalgebra::{DMatrix, SMatrix, SVector};
use rayon::prelude::*;

pub const N_X: usize = 4;
pub const N_U: usize = 2;

/// x = (P_tip, Θ, L).
type StateVec = SVector<f64, N_X>;
type MatXX = SMatrix<f64, N_X, N_X>;
type MatXU = SMatrix<f64, N_X, N_U>;
type MatXA = SMatrix<f64, N_X, N_A>;
type MatXP = SMatrix<f64, N_X, N_P>;

/// Central-difference step sizes, each relative to its quantity's scale.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Steps {
    /// Tip position, mm.
    pub position: f64,
    /// Heading Θ, rad.
    pub heading: f64,
    /// Inserted length L, mm.
    pub length: f64,
    /// Insertion command δ, mm.
    pub insertion: f64,
    /// Curvature command c (dimensionless, |c| <= 1).
    pub curvature: f64,
    /// Relative insertion error e_δ.
    pub insertion_error: f64,
    /// Curvature error e_κ as a fraction of κ_max.
    pub curvature_error: f64,
    /// ln E, ln μ_f, ln F_c (relative changes) and ν (absolute).
    pub log_parameter: f64,
    pub poisson_ratio: f64,
}

/// The core's finite-difference steps, the one copy every linearisation (here and in the Python
/// contract, `needle_py._core.FD_STEPS`) differences with.
pub const FD_STEPS: Steps = Steps {
    position: 1e-3,
    heading: 1e-4,
    length: 1e-3,
    insertion: 1e-3,
    curvature: 1e-4,
    insertion_error: 1e-4,
    curvature_error: 1e-4,
    log_parameter: 1e-4,
    poisson_ratio: 1e-4,
};

impl Default for Steps {
    fn default() -> Self {
        FD_STEPS
    }
}

impl Steps {
    /// The steps by field name, in declaration order.
    pub fn named(&self) -> [(&'static str, f64); 9] {
        [
            ("position", self.position),
            ("heading", self.heading),
            ("length", self.length),
            ("insertion", self.insertion),
            ("curvature", self.curvature),
            ("insertion_error", self.insertion_error),
            ("curvature_error", self.curvature_error),
            ("log_parameter", self.log_parameter),
            ("poisson_ratio", self.poisson_ratio),
        ]
    }

    /// Steps of the reduced state's coordinates (P_tip twice, Θ, L).
    fn state(&self) -> [f64; N_X] {
        [self.position, self.position, self.heading, self.length]
    }

    /// Steps of the actuation errors (e_δ; e_κ in 1/mm).
    fn actuation(&self, max_curvature: f64) -> [f64; N_A] {
        [self.insertion_error, self.curvature_error * max_curvature]
    }

    /// Steps of the persistent parameters in [`crate::params::PERSISTENT_NAMES`] order.
    pub(crate) fn persistent(&self) -> [f64; N_P] {
        [
            self.log_parameter,
            self.poisson_ratio,
            self.log_parameter,
            self.log_parameter,
        ]
    }
}

/// The linear model of one plan (stage t = 1 … T stored at index t − 1; per-time quantities at t).
#[derive(Debug, Clone, PartialEq)]
pub struct Linearization {
    pub sensor: Sensor,
    /// A_t, B_t, V_t (the response to the stage's actuation errors s_a), S_t (to s_p); T each.
    pub a: Vec<MatXX>,
    pub b: Vec<MatXU>,
    pub v: Vec<MatXA>,
    pub s: Vec<MatXP>,
    /// Φ_t = ∂x_t/∂s_p from whole rollouts, t = 0 … T (Φ_0 = 0).
    pub phi: Vec<MatXP>,
    /// H_t = ∂h/∂x (n_z × n_x), t = 0 … T.
    pub h: Vec<DMatrix<f64>>,
    /// H^s_t = Ψ_t − H_t Φ_t (n_z × n_p); zero for the tissue sensor.
    pub hs: Vec<DMatrix<f64>>,
    /// Ψ_t = ∂z_t/∂s_p from whole rollouts (n_z × n_p).
    pub psi: Vec<DMatrix<f64>>,
    /// World sensor: Γ_t = ∂x_t/∂w (n_sources × n_x) for the noise sources w — the initial reduced
    /// state (n_x), then the actuation errors of stage 1 … T (n_a each) — zero for a source that
    /// acts after t. Empty for the tissue sensor, whose H is exact.
    pub gamma: Vec<DMatrix<f64>>,
    /// World sensor: Ω_t = ∂z_t/∂w (n_sources × n_z) from the same rollouts.
    pub omega: Vec<DMatrix<f64>>,
}

impl Linearization {
    pub fn stages(&self) -> usize {
        self.a.len()
    }

    /// Number of noise sources of Γ and Ω (0 for the tissue sensor).
    pub fn n_sources(&self) -> usize {
        self.gamma.first().map_or(0, |g| g.nrows())
    }
}

/// How the perturbed steps solve the tissue: full, or condensed on a band around the plan.
struct Solve<'a> {
    sim: &'a Simulator,
    band: Option<&'a Band>,
}

impl<'a> Solve<'a> {
    /// A solver for steps from `y`, whose displacement field is exact everywhere.
    fn solver_for(&self, y: &State) -> Result<Trajectory<CondensedSolver<'a>>> {
        CondensedSolver::new(self.band, self.sim, y.displacements.clone()).map(Trajectory::new)
    }

    /// x after one unclamped step from `y` (its reduced state moved to `x` first, if given).
    fn step(&self, y: &State, x: Option<[f64; N_X]>, u: [f64; 2], s: &Parameters) -> Result<[f64; N_X]> {
        let mut tissue = self.solver_for(y)?;
        let moved;
        let start = match x {
            Some(x) => {
                moved = self.sim.with_reduced_in(y, x, s, &mut tissue)?;
                &moved
            }
            None => y,
        };
        Ok(self
            .sim
            .reduced(&self.sim.step_unclamped_in(start, u, s, &mut tissue)?.0))
    }
}

/// One stage's Jacobians.
struct StageJacobians {
    a: MatXX,
    b: MatXU,
    v: MatXA,
}

/// (f(+) − f(−)) / (h₊ + h₋) of a reduced-state response.
fn difference(plus: [f64; N_X], minus: [f64; N_X], width: f64) -> StateVec {
    (StateVec::from(plus) - StateVec::from(minus)) / width
}

/// A plan to linearise: at least one stage, and a state before and after each.
pub(crate) fn check_plan_lengths(n_controls: usize, n_states: usize) -> Result<()> {
    if n_controls == 0 {
        return Err(invalid("plan", "has no stages"));
    }
    if n_states != n_controls + 1 {
        return Err(invalid(
            "plan.states",
            format!(
                "expected {} states for {n_controls} controls, got {n_states}",
                n_controls + 1
            ),
        ));
    }
    Ok(())
}

/// Linearises `sim` around the plan with full states `states` (T+1, the first the initial state)
/// and controls `controls` (T) at parameters `nominal` (s_a = 0 taken around its nominal value).
///
/// With a `band` (model §11) every perturbed step and rollout solves the tissue condensed on it,
/// exactly to round-off (a perturbation that leaves the band, or another ν, falls back to full
/// steps); the plan's states must carry full displacement fields, as every state a user sees does.
pub fn linearize(
    sim: &Simulator,
    states: &[State],
    controls: &[[f64; 2]],
    nominal: &Parameters,
    sensor: Sensor,
    steps: &Steps,
    band: Option<&Band>,
) -> Result<Linearization> {
    let t_len = controls.len();
    check_plan_lengths(t_len, states.len())?;
    for y in states {
        sim.check_state(y)?;
    }
    nominal.validate()?;
    if let Some(b) = band {
        b.check_simulator(sim)?;
    }
    let solve = Solve { sim, band };
    let stages: Vec<StageJacobians> = (0..t_len)
        .into_par_iter()
        .map(|t| stage_jacobians(&solve, &states[t], controls[t], nominal, steps))
        .collect::<Result<_>>()?;
    let h: Vec<DMatrix<f64>> = states
        .par_iter()
        .map(|y| observation_jacobian(&solve, y, sensor, steps))
        .collect::<Result<_>>()?;
    let (phi, psi) = persistent_sensitivities(&solve, states, controls, nominal, sensor, steps)?;
    let a: Vec<MatXX> = stages.iter().map(|j| j.a).collect();
    let s = s_from_phi(&a, &phi);
    let hs = if sensor == Sensor::World {
        hs_from_psi(&h, &phi, &psi)
    } else {
        vec![DMatrix::zeros(sensor.dimension(), N_P); t_len + 1]
    };
    let (gamma, omega) = if sensor == Sensor::World {
        noise_responses(&solve, states, controls, nominal, steps)?
    } else {
        (Vec::new(), Vec::new())
    };
    let lin = Linearization {
        sensor,
        b: stages.iter().map(|j| j.b).collect(),
        v: stages.iter().map(|j| j.v).collect(),
        a,
        s,
        phi,
        h,
        hs,
        psi,
        gamma,
        omega,
    };
    lin.check_finite()?;
    Ok(lin)
}

impl Linearization {
    /// Every matrix finite, else a numerical failure naming the first that is not.
    fn check_finite(&self) -> Result<()> {
        fn all<'a, R: nalgebra::Dim, C: nalgebra::Dim, S: nalgebra::RawStorage<f64, R, C> + 'a>(
            name: &str,
            ms: impl IntoIterator<Item = &'a nalgebra::Matrix<f64, R, C, S>>,
        ) -> Result<()> {
            for (t, m) in ms.into_iter().enumerate() {
                if m.iter().any(|v| !v.is_finite()) {
                    return Err(CoreError::Numerical(format!(
                        "linearize: {name}[{t}] is not finite"
                    )));
                }
            }
            Ok(())
        }
        all("A", &self.a)?;
        all("B", &self.b)?;
        all("V", &self.v)?;
        all("S", &self.s)?;
        all("Phi", &self.phi)?;
        all("H", &self.h)?;
        all("Hs", &self.hs)?;
        all("Psi", &self.psi)?;
        all("Gamma", &self.gamma)?;
        all("Omega", &self.omega)
    }
}

/// A_t, B_t, V_t by one-step central differences from the stored state y*_{t−1} (model §5); the
/// step is unclamped so the model holds on both sides of a control bound.
fn stage_jacobians(
    solve: &Solve<'_>,
    y: &State,
    u: [f64; 2],
    nominal: &Parameters,
    steps: &Steps,
) -> Result<StageJacobians> {
    let sim = solve.sim;
    let x = sim.reduced(y);
    let mut jac = StageJacobians {
        a: MatXX::zeros(),
        b: MatXU::zeros(),
        v: MatXA::zeros(),
    };
    for (j, h) in steps.state().into_iter().enumerate() {
        let (mut xp, mut xm) = (x, x);
        xp[j] += h;
        xm[j] -= h;
        let col = difference(
            solve.step(y, Some(xp), u, nominal)?,
            solve.step(y, Some(xm), u, nominal)?,
            2.0 * h,
        );
        jac.a.set_column(j, &col);
    }
    for (j, h) in [steps.insertion, steps.curvature].into_iter().enumerate() {
        let (mut up, mut um) = (u, u);
        up[j] += h;
        um[j] -= h;
        jac.b.set_column(
            j,
            &difference(
                solve.step(y, None, up, nominal)?,
                solve.step(y, None, um, nominal)?,
                2.0 * h,
            ),
        );
    }
    for (j, h) in steps
        .actuation(sim.config().needle.max_curvature)
        .into_iter()
        .enumerate()
    {
        let col = difference(
            solve.step(y, None, u, &nominal.with_actuation_step(j, h))?,
            solve.step(y, None, u, &nominal.with_actuation_step(j, -h))?,
            2.0 * h,
        );
        jac.v.set_column(j, &col);
    }
    Ok(jac)
}

/// H_t = ∂h/∂x: exact for the tissue sensor ([I₂ 0 0]); central differences of the world
/// observation with the deformation held for the world sensor.
fn observation_jacobian(solve: &Solve<'_>, y: &State, sensor: Sensor, steps: &Steps) -> Result<DMatrix<f64>> {
    let sim = solve.sim;
    if sensor == Sensor::Tissue {
        return Ok(DMatrix::from_row_slice(
            2,
            N_X,
            &[1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0],
        ));
    }
    let x = sim.reduced(y);
    let mut h = DMatrix::zeros(sensor.dimension(), N_X);
    for (j, step) in steps.state().into_iter().enumerate() {
        let (mut xp, mut xm) = (x, x);
        xp[j] += step;
        xm[j] -= step;
        let moved = |x: [f64; N_X]| -> Result<State> {
            sim.with_reduced_in(y, x, &sim.config().nominal, &mut solve.solver_for(y)?)
        };
        let zp = sim.observe(&moved(xp)?, sensor);
        let zm = sim.observe(&moved(xm)?, sensor);
        for i in 0..zp.len() {
            h[(i, j)] = (zp[i] - zm[i]) / (2.0 * step);
        }
    }
    Ok(h)
}

/// The sides (h₊, h₋) of the difference in persistent parameter `j`: central, for ν shrunk to a
/// tenth of the distance to the nearer bound of (-1, 0.5), so that a valid ν = 0.4999 is never
/// differenced at or past 0.5. The stiffness goes as 1/(1 − 2ν), so the response's derivatives
/// in ν grow like powers of 1/(0.5 − ν): a step that is a fixed fraction d/10 of that distance
/// keeps the central difference's relative error near (h/d)² ≈ 1%, where the one-sided
/// difference with the nominal step (h₊ = d/2, h₋ = 1e-4 at ν = 0.4999) was 9% off.
pub(crate) fn persistent_sides(nominal: &Parameters, j: usize, h: f64) -> (f64, f64) {
    if j != 1 {
        return (h, h);
    }
    let nu = nominal.poisson_ratio;
    let h = h.min(0.1 * (0.5 - nu)).min(0.1 * (nu + 1.0));
    (h, h)
}

/// Φ_t = ∂x_t/∂s_p and Ψ_t = ∂z_t/∂s_p from whole perturbed rollouts (model §5): s_p shapes the
/// deformation already present at every stage, which a one-step derivative cannot see.
fn persistent_sensitivities(
    solve: &Solve<'_>,
    states: &[State],
    controls: &[[f64; 2]],
    nominal: &Parameters,
    sensor: Sensor,
    steps: &Steps,
) -> Result<(Vec<MatXP>, Vec<DMatrix<f64>>)> {
    let t_len = controls.len();
    let hp = steps.persistent();
    let rollouts: Vec<Track> = (0..2 * N_P)
        .into_par_iter()
        .map(|k| {
            let j = k / 2;
            let (plus, minus) = persistent_sides(nominal, j, hp[j]);
            let s = nominal.with_persistent_step(j, if k % 2 == 0 { plus } else { -minus });
            track(solve, states[0].clone(), controls, &s, &s, sensor)
        })
        .collect::<Result<_>>()?;
    let mut phi = vec![MatXP::zeros(); t_len + 1];
    let mut psi = vec![DMatrix::zeros(sensor.dimension(), N_P); t_len + 1];
    for j in 0..N_P {
        let ((xp, zp), (xm, zm)) = (&rollouts[2 * j], &rollouts[2 * j + 1]);
        let (plus, minus) = persistent_sides(nominal, j, hp[j]);
        let width = plus + minus;
        for t in 0..=t_len {
            phi[t].set_column(j, &difference(xp[t], xm[t], width));
            for i in 0..zp[t].len() {
                psi[t][(i, j)] = (zp[t][i] - zm[t][i]) / width;
            }
        }
    }
    Ok((phi, psi))
}

/// S_t = Φ_t − A_t Φ_{t−1}: the persistent parameters' effect on stage t that the propagated
/// earlier effect does not explain (stage t = 1 … T stored at t − 1).
fn s_from_phi(a: &[MatXX], phi: &[MatXP]) -> Vec<MatXP> {
    a.iter()
        .enumerate()
        .map(|(t, a)| phi[t + 1] - a * phi[t])
        .collect()
}

/// H^s_t = Ψ_t − H_t Φ_t: the observation's direct dependence on s_p (the world sensor sees the
/// deformation, which the reduced state does not carry).
fn hs_from_psi(h: &[DMatrix<f64>], phi: &[MatXP], psi: &[DMatrix<f64>]) -> Vec<DMatrix<f64>> {
    h.iter()
        .zip(phi)
        .zip(psi)
        .map(|((h, phi), psi)| {
            let h_phi = h * phi;
            DMatrix::from_fn(psi.nrows(), N_P, |i, j| psi[(i, j)] - h_phi[(i, j)])
        })
        .collect()
}

/// The reduced states and observations of one rollout, from its first stage on.
type Track = (Vec<[f64; N_X]>, Vec<Vec<f64>>);

/// Rolls `controls` on from `y` (unclamped) with parameters `first` for the first stage and `rest`
/// after it, recording x_t and z_t.
fn track(
    solve: &Solve<'_>,
    mut y: State,
    controls: &[[f64; 2]],
    first: &Parameters,
    rest: &Parameters,
    sensor: Sensor,
) -> Result<Track> {
    let sim = solve.sim;
    let mut tissue = solve.solver_for(&y)?;
    let mut xs = vec![sim.reduced(&y)];
    let mut zs = vec![sim.observe(&y, sensor)];
    for (t, &u) in controls.iter().enumerate() {
        y = sim
            .step_unclamped_in(&y, u, if t == 0 { first } else { rest }, &mut tissue)?
            .0;
        xs.push(sim.reduced(&y));
        zs.push(sim.observe(&y, sensor));
    }
    Ok((xs, zs))
}

/// Γ and Ω of [`Linearization`]: central differences of rollouts perturbed in one noise source,
/// the initial reduced state from y*_0 (as [`Simulator::with_reduced`] perturbs it) and the
/// actuation errors of stage k + 1 from y*_k (only that stage's s_a moved). The entry lies on the
/// tissue boundary, so a tip-position component whose perturbation would leave the tissue is
/// differenced one-sidedly into it (no stage ever starts from a tip outside).
/// Cost: 2 · (n_x · T + n_a · T (T + 1) / 2) steps.
/// (Γ_t, Ω_t) for t = 0 … T.
type NoiseResponses = (Vec<DMatrix<f64>>, Vec<DMatrix<f64>>);

fn noise_responses(
    solve: &Solve<'_>,
    states: &[State],
    controls: &[[f64; 2]],
    nominal: &Parameters,
    steps: &Steps,
) -> Result<NoiseResponses> {
    let sim = solve.sim;
    let t_len = controls.len();
    let sensor = Sensor::World;
    let n_z = sensor.dimension();
    let n_src = N_X + N_A * t_len;
    let hx = steps.state();
    let ha = steps.actuation(sim.config().needle.max_curvature);
    let x0 = sim.reduced(&states[0]);
    // The first stage a source acts on, and (x_t, z_t) for t = first … T with it moved by `eps`.
    let first_of = |src: usize| if src < N_X { 0 } else { (src - N_X) / N_A };
    let perturbed = |src: usize, eps: f64| -> Result<Track> {
        if src < N_X {
            let mut x = x0;
            x[src] += eps;
            // The perturbed start is made with full steps: `track` condenses from its exact field.
            track(
                solve,
                sim.with_reduced(&states[0], x)?,
                controls,
                nominal,
                nominal,
                sensor,
            )
        } else {
            let k = first_of(src);
            let s = nominal.with_actuation_step((src - N_X) % N_A, eps);
            track(solve, states[k].clone(), &controls[k..], &s, nominal, sensor)
        }
    };
    let inside = |src: usize, eps: f64| -> bool {
        let mut p = [x0[0], x0[1]];
        p[src] += eps;
        sim.material_point(p).inside()
    };
    let step_of = |src: usize| if src < N_X { hx[src] } else { ha[(src - N_X) % N_A] };
    let results: Vec<(f64, Track, Track)> = (0..n_src)
        .into_par_iter()
        .map(|src| {
            let h = step_of(src);
            // Sides of the difference: (+h, −h), or one-sided into the tissue for a tip moved out.
            let (hp, hm) = if src < 2 && !inside(src, -h) {
                (h, 0.0)
            } else if src < 2 && !inside(src, h) {
                (0.0, -h)
            } else {
                (h, -h)
            };
            Ok((hp - hm, perturbed(src, hp)?, perturbed(src, hm)?))
        })
        .collect::<Result<_>>()?;
    let mut gamma = vec![DMatrix::zeros(n_src, N_X); t_len + 1];
    let mut omega = vec![DMatrix::zeros(n_src, n_z); t_len + 1];
    for (src, (width, (xp, zp), (xm, zm))) in results.into_iter().enumerate() {
        let first = first_of(src);
        // A stage's actuation error acts on the states after it, not on the one it starts from.
        let skip = usize::from(src >= N_X);
        for (j, t) in (first..=t_len).enumerate().skip(skip) {
            for i in 0..N_X {
                gamma[t][(src, i)] = (xp[j][i] - xm[j][i]) / width;
            }
            for i in 0..n_z {
                omega[t][(src, i)] = (zp[j][i] - zm[j][i]) / width;
            }
        }
    }
    Ok((gamma, omega))
}
