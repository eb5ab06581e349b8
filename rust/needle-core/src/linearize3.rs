//! Finite-difference linearisation of the 3-D simulator around a plan (model §14): the scheme of
//! [`crate::linearize`] in x = (P_tip, ξ, L), ξ in the chart of a fixed frame (the entry frame for
//! the package's plans), u = (δ, c1, c2), actuation errors (e_δ, e_k1, e_k2) and the persistent
//! s_p = (ln E, ν, ln μ_f, ln F_c). It computes what the Python contract's `finite_differences`
//! computes for `NeedleSystem3`, in parallel and, with a band, on the condensed tissue.

use crate::condensed::{Band, CondensedSolver};
use crate::error::{invalid, CoreError, Result};
use crate::linearize::{check_plan_lengths, persistent_sides, Steps};
use crate::montecarlo3::{observation_size3, N_X3};
use crate::needle3::Frame;
use crate::observation::Sensor;
use crate::params::{Parameters3, N_PERSISTENT as N_P};
use crate::sim3::{Simulator3, Trajectory3};
use crate::state3::State3;
use nalgebra::DMatrix;
use rayon::prelude::*;

const N_U3: usize = 3;
const N_A3: usize = 3;

/// The linear model of one 3-D plan, laid out as [`crate::linearize::Linearization`] (stage
/// t = 1 … T at index t − 1; per-time quantities at t): A (7×7), B (7×3), V (7×3), S and Φ (7×4),
/// H, H^s, Ψ (n_z × ·), and for the world sensor Γ, Ω over the 7 + 3T noise sources.
#[derive(Debug, Clone, PartialEq)]
pub struct Linearization3 {
    pub sensor: Sensor,
    pub a: Vec<DMatrix<f64>>,
    pub b: Vec<DMatrix<f64>>,
    pub v: Vec<DMatrix<f64>>,
    pub s: Vec<DMatrix<f64>>,
    pub phi: Vec<DMatrix<f64>>,
    pub h: Vec<DMatrix<f64>>,
    pub hs: Vec<DMatrix<f64>>,
    pub psi: Vec<DMatrix<f64>>,
    pub gamma: Vec<DMatrix<f64>>,
    pub omega: Vec<DMatrix<f64>>,
}

impl Steps {
    /// Steps of the 3-D reduced state's coordinates (P_tip thrice, ξ thrice, L).
    fn state3(&self) -> [f64; N_X3] {
        let (p, r) = (self.position, self.heading);
        [p, p, p, r, r, r, self.length]
    }

    /// Steps of (e_δ, e_k1, e_k2), the curvature errors in 1/mm.
    fn actuation3(&self, max_curvature: f64) -> [f64; N_A3] {
        let k = self.curvature_error * max_curvature;
        [self.insertion_error, k, k]
    }
}

/// How the perturbed steps solve the tissue, and the chart of ξ.
struct Solve3<'a> {
    sim: &'a Simulator3,
    band: Option<&'a Band<3>>,
    chart: &'a Frame,
}

type Tissue<'a> = Trajectory3<CondensedSolver<'a, 3, crate::tet::TetMesh>>;

impl<'a> Solve3<'a> {
    fn solver_for(&self, y: &State3) -> Result<Tissue<'a>> {
        CondensedSolver::new(self.band, self.sim, y.displacements.clone()).map(Trajectory3::new)
    }

    fn reduced(&self, y: &State3) -> [f64; N_X3] {
        self.sim.reduced(y, self.chart)
    }

    /// x after one unclamped step from `y` (its reduced state moved to `x` first, if given).
    fn step(&self, y: &State3, x: Option<[f64; N_X3]>, u: [f64; 3], s: &Parameters3) -> Result<[f64; N_X3]> {
        let mut tissue = self.solver_for(y)?;
        let nominal = self.sim.config().nominal;
        let moved;
        let start = match x {
            Some(x) => {
                moved = self
                    .sim
                    .with_reduced_in(y, x, self.chart, &nominal, &mut tissue)?;
                &moved
            }
            None => y,
        };
        Ok(self.reduced(&self.sim.step_unclamped_in(start, u, s, &mut tissue)?.0))
    }
}

/// (f(+) − f(−)) / width as a column.
fn column(plus: &[f64], minus: &[f64], width: f64) -> Vec<f64> {
    plus.iter().zip(minus).map(|(p, m)| (p - m) / width).collect()
}

/// Linearises `sim` around the plan with full states `states` (T+1) and controls `controls` (T),
/// ξ against `chart`, at the scene's nominal parameters (s_a = 0). With a `band` every perturbed
/// step and rollout solves the tissue condensed on it, exactly to round-off (a perturbation that
/// leaves it, or another ν, falls back to full solves).
pub fn linearize3(
    sim: &Simulator3,
    states: &[State3],
    controls: &[[f64; 3]],
    chart: &Frame,
    sensor: Sensor,
    steps: &Steps,
    band: Option<&Band<3>>,
) -> Result<Linearization3> {
    let t_len = controls.len();
    check_plan_lengths(t_len, states.len())?;
    for y in states {
        sim.check_state(y)?;
    }
    crate::error::check_finite("chart", chart.as_slice())?;
    crate::error::check_finite("controls", controls.as_flattened())?;
    if let Some(b) = band {
        b.check_simulator(sim)?;
    }
    let nominal = sim.config().nominal;
    nominal.validate()?;
    let solve = Solve3 { sim, band, chart };
    let stages: Vec<[DMatrix<f64>; 3]> = (0..t_len)
        .into_par_iter()
        .map(|t| stage_jacobians(&solve, &states[t], controls[t], &nominal, steps))
        .collect::<Result<_>>()?;
    let h: Vec<DMatrix<f64>> = states
        .par_iter()
        .map(|y| observation_jacobian(&solve, y, sensor, steps))
        .collect::<Result<_>>()?;
    let (phi, psi) = persistent_sensitivities(&solve, states, controls, &nominal, sensor, steps)?;
    let mut a = Vec::with_capacity(t_len);
    let mut b = Vec::with_capacity(t_len);
    let mut v = Vec::with_capacity(t_len);
    for [at, bt, vt] in stages {
        a.push(at);
        b.push(bt);
        v.push(vt);
    }
    let s = (0..t_len).map(|t| &phi[t + 1] - &a[t] * &phi[t]).collect();
    let hs = h
        .iter()
        .zip(&phi)
        .zip(&psi)
        .map(|((h, phi), psi)| psi - h * phi)
        .collect();
    let (gamma, omega) = if sensor == Sensor::World {
        noise_responses(&solve, states, controls, &nominal, steps)?
    } else {
        (Vec::new(), Vec::new())
    };
    let lin = Linearization3 {
        sensor,
        a,
        b,
        v,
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

impl Linearization3 {
    pub fn stages(&self) -> usize {
        self.a.len()
    }

    /// Every matrix finite, else a numerical failure naming the first that is not.
    fn check_finite(&self) -> Result<()> {
        for (name, ms) in [
            ("A", &self.a),
            ("B", &self.b),
            ("V", &self.v),
            ("S", &self.s),
            ("Phi", &self.phi),
            ("H", &self.h),
            ("Hs", &self.hs),
            ("Psi", &self.psi),
            ("Gamma", &self.gamma),
            ("Omega", &self.omega),
        ] {
            if let Some(t) = ms.iter().position(|m| m.iter().any(|v| !v.is_finite())) {
                return Err(CoreError::Numerical(format!(
                    "linearize: {name}[{t}] is not finite"
                )));
            }
        }
        Ok(())
    }
}

/// A_t, B_t, V_t by one-step central differences from y*_{t−1}, unclamped.
fn stage_jacobians(
    solve: &Solve3<'_>,
    y: &State3,
    u: [f64; 3],
    nominal: &Parameters3,
    steps: &Steps,
) -> Result<[DMatrix<f64>; 3]> {
    let x = solve.reduced(y);
    let mut a = DMatrix::zeros(N_X3, N_X3);
    for (j, h) in steps.state3().into_iter().enumerate() {
        let (mut xp, mut xm) = (x, x);
        xp[j] += h;
        xm[j] -= h;
        let plus = solve.step(y, Some(xp), u, nominal)?;
        let minus = solve.step(y, Some(xm), u, nominal)?;
        a.set_column(j, &column(&plus, &minus, 2.0 * h).into());
    }
    let mut b = DMatrix::zeros(N_X3, N_U3);
    for (j, h) in [steps.insertion, steps.curvature, steps.curvature]
        .into_iter()
        .enumerate()
    {
        let (mut up, mut um) = (u, u);
        up[j] += h;
        um[j] -= h;
        let plus = solve.step(y, None, up, nominal)?;
        let minus = solve.step(y, None, um, nominal)?;
        b.set_column(j, &column(&plus, &minus, 2.0 * h).into());
    }
    let mut v = DMatrix::zeros(N_X3, N_A3);
    let max_curvature = solve.sim.config().needle.max_curvature;
    for (j, h) in steps.actuation3(max_curvature).into_iter().enumerate() {
        let plus = solve.step(y, None, u, &nominal.with_actuation_step(j, h))?;
        let minus = solve.step(y, None, u, &nominal.with_actuation_step(j, -h))?;
        v.set_column(j, &column(&plus, &minus, 2.0 * h).into());
    }
    Ok([a, b, v])
}

/// H_t = ∂h/∂x: [I₃ 0] for the tissue sensor (it sees the tip's material point, which x sets);
/// central differences of the world observation of the moved state.
fn observation_jacobian(
    solve: &Solve3<'_>,
    y: &State3,
    sensor: Sensor,
    steps: &Steps,
) -> Result<DMatrix<f64>> {
    let n_z = observation_size3(sensor);
    if sensor == Sensor::Tissue {
        return Ok(DMatrix::from_fn(n_z, N_X3, |i, j| f64::from(u8::from(i == j))));
    }
    let sim = solve.sim;
    let x = solve.reduced(y);
    let mut h = DMatrix::zeros(n_z, N_X3);
    for (j, step) in steps.state3().into_iter().enumerate() {
        let (mut xp, mut xm) = (x, x);
        xp[j] += step;
        xm[j] -= step;
        let moved = |x: [f64; N_X3]| -> Result<State3> {
            sim.with_reduced_in(
                y,
                x,
                solve.chart,
                &sim.config().nominal,
                &mut solve.solver_for(y)?,
            )
        };
        let zp = sim.observe(&moved(xp)?, sensor);
        let zm = sim.observe(&moved(xm)?, sensor);
        h.set_column(j, &column(&zp, &zm, 2.0 * step).into());
    }
    Ok(h)
}

/// The reduced states and observations of one rollout, from its first stage on.
type Track = (Vec<[f64; N_X3]>, Vec<Vec<f64>>);

/// Rolls `controls` on from `y` (unclamped) with parameters `first` for the first stage and `rest`
/// after it, recording x_t and z_t.
fn track(
    solve: &Solve3<'_>,
    mut y: State3,
    controls: &[[f64; 3]],
    first: &Parameters3,
    rest: &Parameters3,
    sensor: Sensor,
) -> Result<Track> {
    let sim = solve.sim;
    let mut tissue = solve.solver_for(&y)?;
    let mut xs = vec![solve.reduced(&y)];
    let mut zs = vec![sim.observe(&y, sensor)];
    for (t, &u) in controls.iter().enumerate() {
        let s = if t == 0 { first } else { rest };
        y = sim.step_unclamped_in(&y, u, s, &mut tissue)?.0;
        xs.push(solve.reduced(&y));
        zs.push(sim.observe(&y, sensor));
    }
    Ok((xs, zs))
}

/// Responses of x_t and z_t over t = 0 … T: (Φ, Ψ) to s_p, or (Γ, Ω) to the noise sources.
type Responses = (Vec<DMatrix<f64>>, Vec<DMatrix<f64>>);

/// Φ_t = ∂x_t/∂s_p and Ψ_t = ∂z_t/∂s_p from whole perturbed rollouts (ν differenced as in 2-D).
fn persistent_sensitivities(
    solve: &Solve3<'_>,
    states: &[State3],
    controls: &[[f64; 3]],
    nominal: &Parameters3,
    sensor: Sensor,
    steps: &Steps,
) -> Result<Responses> {
    let t_len = controls.len();
    let n_z = observation_size3(sensor);
    let hp = steps.persistent();
    let sides: Vec<(f64, f64)> = (0..N_P)
        .map(|j| persistent_sides(&nominal.common, j, hp[j]))
        .collect();
    let rollouts: Vec<Track> = (0..2 * N_P)
        .into_par_iter()
        .map(|k| {
            let (plus, minus) = sides[k / 2];
            let s = nominal.with_persistent_step(k / 2, if k % 2 == 0 { plus } else { -minus });
            track(solve, states[0].clone(), controls, &s, &s, sensor)
        })
        .collect::<Result<_>>()?;
    let mut phi = vec![DMatrix::zeros(N_X3, N_P); t_len + 1];
    let mut psi = vec![DMatrix::zeros(n_z, N_P); t_len + 1];
    for (j, &(plus, minus)) in sides.iter().enumerate() {
        let ((xp, zp), (xm, zm)) = (&rollouts[2 * j], &rollouts[2 * j + 1]);
        for t in 0..=t_len {
            phi[t].set_column(j, &column(&xp[t], &xm[t], plus + minus).into());
            psi[t].set_column(j, &column(&zp[t], &zm[t], plus + minus).into());
        }
    }
    Ok((phi, psi))
}

/// Γ and Ω: central differences of rollouts perturbed in one noise source, the initial reduced
/// state from y*_0 (moved by full solves; a side `with_reduced` refuses is left out, the
/// difference one-sided) and the actuation errors of stage k + 1 from y*_k.
fn noise_responses(
    solve: &Solve3<'_>,
    states: &[State3],
    controls: &[[f64; 3]],
    nominal: &Parameters3,
    steps: &Steps,
) -> Result<Responses> {
    let sim = solve.sim;
    let t_len = controls.len();
    let sensor = Sensor::World;
    let n_z = observation_size3(sensor);
    let n_src = N_X3 + N_A3 * t_len;
    let hx = steps.state3();
    let ha = steps.actuation3(sim.config().needle.max_curvature);
    let x0 = solve.reduced(&states[0]);
    let first_of = |src: usize| if src < N_X3 { 0 } else { (src - N_X3) / N_A3 };
    // The start moved by eps in source src < N_X3, or None where with_reduced refuses it.
    let moved_start = |src: usize, eps: f64| -> Result<Option<State3>> {
        let mut x = x0;
        x[src] += eps;
        match sim.with_reduced(&states[0], x, solve.chart, nominal) {
            Ok(y) => Ok(Some(y)),
            Err(CoreError::InvalidInput { .. }) => Ok(None),
            Err(e) => Err(e),
        }
    };
    let results: Vec<(f64, Track, Track)> = (0..n_src)
        .into_par_iter()
        .map(|src| {
            if src < N_X3 {
                let h = hx[src];
                let (yp, hp) = match moved_start(src, h)? {
                    Some(y) => (y, h),
                    None => (states[0].clone(), 0.0),
                };
                let (ym, hm) = match moved_start(src, -h)? {
                    Some(y) => (y, -h),
                    None => (states[0].clone(), 0.0),
                };
                if hp == hm {
                    return Err(invalid(
                        "plan.states",
                        format!("the initial state cannot be moved either way in x[{src}]"),
                    ));
                }
                let plus = track(solve, yp, controls, nominal, nominal, sensor)?;
                let minus = track(solve, ym, controls, nominal, nominal, sensor)?;
                Ok((hp - hm, plus, minus))
            } else {
                let (k, j) = (first_of(src), (src - N_X3) % N_A3);
                let h = ha[j];
                let sides = [h, -h].map(|e| {
                    let s = nominal.with_actuation_step(j, e);
                    track(solve, states[k].clone(), &controls[k..], &s, nominal, sensor)
                });
                let [plus, minus] = sides;
                Ok((2.0 * h, plus?, minus?))
            }
        })
        .collect::<Result<_>>()?;
    let mut gamma = vec![DMatrix::zeros(n_src, N_X3); t_len + 1];
    let mut omega = vec![DMatrix::zeros(n_src, n_z); t_len + 1];
    for (src, (width, (xp, zp), (xm, zm))) in results.into_iter().enumerate() {
        let first = first_of(src);
        // A stage's actuation error acts on the states after it, not on the one it starts from.
        let skip = usize::from(src >= N_X3);
        for (j, t) in (first..=t_len).enumerate().skip(skip) {
            gamma[t].set_row(
                src,
                &column(&xp[j], &xm[j], width)
                    .into_iter()
                    .collect::<Vec<_>>()
                    .into(),
            );
            omega[t].set_row(
                src,
                &column(&zp[j], &zm[j], width)
                    .into_iter()
                    .collect::<Vec<_>>()
                    .into(),
            );
        }
    }
    Ok((gamma, omega))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim3::tests::{nominal, simulator_with};

    fn plan(sim: &Simulator3) -> (Vec<State3>, Vec<[f64; 3]>) {
        let controls = vec![
            [4.0, 0.3, -0.2],
            [4.0, -0.1, 0.4],
            [3.0, 0.5, 0.1],
            [4.0, 0.0, -0.3],
        ];
        let mut states = vec![sim.initial_state()];
        for &u in &controls {
            let next = sim.step(states.last().unwrap(), u, &nominal()).unwrap().0;
            states.push(next);
        }
        (states, controls)
    }

    fn max_difference(a: &[DMatrix<f64>], b: &[DMatrix<f64>]) -> f64 {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs().max())
            .fold(0.0, f64::max)
    }

    #[test]
    fn a_column_is_the_hand_differenced_step() {
        let sim = simulator_with(false, 5.0, vec![]);
        let (states, controls) = plan(&sim);
        let chart = states[0].frame;
        let lin = linearize3(
            &sim,
            &states,
            &controls,
            &chart,
            Sensor::Tissue,
            &Steps::default(),
            None,
        )
        .unwrap();
        // B's insertion column at stage 3 by hand, with the simulator's own unclamped step.
        let (y, u, h) = (&states[2], controls[2], Steps::default().insertion);
        let after = |d: f64| {
            sim.reduced(
                &sim.step_unclamped(y, [u[0] + d, u[1], u[2]], &nominal())
                    .unwrap()
                    .0,
                &chart,
            )
        };
        let (p, m) = (after(h), after(-h));
        for i in 0..N_X3 {
            let want = (p[i] - m[i]) / (2.0 * h);
            assert!(
                (lin.b[2][(i, 0)] - want).abs() < 1e-12,
                "{i}: {} vs {want}",
                lin.b[2][(i, 0)]
            );
        }
        // Moving the tip along the insertion moves it one to one: A's position block near I.
        assert!((lin.a[1][(0, 0)] - 1.0).abs() < 0.2, "{}", lin.a[1][(0, 0)]);
    }

    #[test]
    fn condensed_equals_full_and_threads_do_not_matter() {
        let sim = simulator_with(false, 5.0, vec![]);
        let (states, controls) = plan(&sim);
        let chart = states[0].frame;
        let path: Vec<[f64; 3]> = states.last().unwrap().shaft.iter().map(|p| p.pos).collect();
        let band = Band::new(&sim, &path, &[], 6.0, nominal().common.poisson_ratio).unwrap();
        let run = |band: Option<&Band<3>>, threads: usize| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| {
                    linearize3(
                        &sim,
                        &states,
                        &controls,
                        &chart,
                        Sensor::World,
                        &Steps::default(),
                        band,
                    )
                })
                .unwrap()
        };
        let full = run(None, 1);
        let condensed = run(Some(&band), 2);
        assert_eq!(full, run(None, 2));
        for (name, a, b) in [
            ("A", &full.a, &condensed.a),
            ("B", &full.b, &condensed.b),
            ("V", &full.v, &condensed.v),
            ("Phi", &full.phi, &condensed.phi),
            ("H", &full.h, &condensed.h),
            ("Gamma", &full.gamma, &condensed.gamma),
            ("Omega", &full.omega, &condensed.omega),
        ] {
            let d = max_difference(a, b);
            assert!(d < 1e-6, "{name}: condensed differs by {d}");
        }
        assert_eq!(full.gamma.len(), controls.len() + 1);
        assert_eq!(full.gamma[0].nrows(), N_X3 + N_A3 * controls.len());
    }

    #[test]
    fn a_plan_that_does_not_fit_is_refused() {
        let sim = simulator_with(true, 5.0, vec![]);
        let (states, controls) = plan(&sim);
        let chart = states[0].frame;
        let refused = |states: &[State3], controls: &[[f64; 3]]| {
            linearize3(
                &sim,
                states,
                controls,
                &chart,
                Sensor::Tissue,
                &Steps::default(),
                None,
            )
            .unwrap_err()
            .to_string()
        };
        let err = refused(&states[..3], &controls);
        assert!(err.contains("plan.states"), "{err}");
        let err = refused(&states[..1], &[]);
        assert!(err.contains("plan"), "{err}");
    }
}
