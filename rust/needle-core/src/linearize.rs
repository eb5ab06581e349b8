//! Finite-difference linearisation of the simulator around a plan (DESIGN §5).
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

use crate::error::{invalid, Result};
use crate::sim::{Parameters, Simulator, State};
use rayon::prelude::*;

pub const N_X: usize = 4;
pub const N_U: usize = 2;
pub const N_A: usize = 2;
pub const N_P: usize = 4;

/// Names of the persistent parameters in the order of S's columns (log space where marked).
pub const PERSISTENT_NAMES: [&str; N_P] = ["ln_youngs_modulus", "poisson_ratio", "ln_friction", "ln_cutting_force"];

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

impl Default for Steps {
    fn default() -> Self {
        Self {
            position: 1e-3,
            heading: 1e-4,
            length: 1e-3,
            insertion: 1e-3,
            curvature: 1e-4,
            insertion_error: 1e-4,
            curvature_error: 1e-4,
            log_parameter: 1e-4,
            poisson_ratio: 1e-4,
        }
    }
}

/// The linear model of one plan; arrays row-major with the shapes given.
#[derive(Debug, Clone, PartialEq)]
pub struct Linearization {
    pub stages: usize,
    /// Observation size: 2 (tissue sensor) or 4 (world sensor).
    pub n_z: usize,
    /// A (T, n_x, n_x).
    pub a: Vec<f64>,
    /// B (T, n_x, n_u).
    pub b: Vec<f64>,
    /// V (T, n_x, n_a): actuation noise (e_δ, e_κ) of the stage.
    pub v: Vec<f64>,
    /// S (T, n_x, n_p).
    pub s: Vec<f64>,
    /// Φ (T+1, n_x, n_p): whole-rollout sensitivities, Φ_0 = 0.
    pub phi: Vec<f64>,
    /// H (T+1, n_z, n_x).
    pub h: Vec<f64>,
    /// H^s (T+1, n_z, n_p) = Ψ − H Φ; zero for the tissue sensor.
    pub hs: Vec<f64>,
    /// Ψ (T+1, n_z, n_p) = ∂z_t/∂s_p from whole rollouts (for the tissue sensor the rows of Φ it sees).
    pub psi: Vec<f64>,
    /// Number of noise sources in Γ and Ω: n_x (the initial reduced state) + n_a · T (the actuation
    /// errors of stage 1 … T, in that order); 0 for the tissue sensor, whose H is exact.
    pub n_sources: usize,
    /// Γ (T+1, n_sources, n_x): ∂x_t/∂w from whole rollouts, zero for a source that acts after t.
    pub gamma: Vec<f64>,
    /// Ω (T+1, n_sources, n_z): ∂z_t/∂w from the same rollouts.
    pub omega: Vec<f64>,
}

/// s with its persistent part moved by `eps` along column `j` (log space for E, μ_f, F_c).
fn perturb_persistent(s: &Parameters, j: usize, eps: f64) -> Parameters {
    let mut p = *s;
    match j {
        0 => p.youngs_modulus *= eps.exp(),
        1 => p.poisson_ratio += eps,
        2 => p.friction *= eps.exp(),
        _ => p.cutting_force *= eps.exp(),
    }
    p
}

/// Linearises `sim` around the plan with full states `states` (T+1, the first the initial state)
/// and controls `controls` (T) at parameters `nominal` (s_a = 0 taken around its nominal value).
pub fn linearize(sim: &Simulator, states: &[State], controls: &[[f64; 2]], nominal: &Parameters, world_sensor: bool, steps: &Steps) -> Result<Linearization> {
    let t_len = controls.len();
    if t_len == 0 {
        return Err(invalid("plan", "has no stages"));
    }
    if states.len() != t_len + 1 {
        return Err(invalid("plan.states", format!("expected {} states for {} controls, got {}", t_len + 1, t_len, states.len())));
    }
    for y in states {
        sim.check_state(y)?;
    }
    nominal.validate()?;
    let kmax = sim.config().needle.max_curvature;
    let n_z = if world_sensor { 4 } else { 2 };

    // One-step Jacobians per stage.
    let per_stage: Vec<Result<([f64; 16], [f64; 8], [f64; 8], Vec<f64>)>> = (0..t_len)
        .into_par_iter()
        .map(|t| {
            let y = &states[t];
            let u = controls[t];
            let x = sim.reduced(y);
            let f = |yy: &State, uu: [f64; 2], ss: &Parameters| -> Result<[f64; 4]> { Ok(sim.reduced(&sim.step_unclamped(yy, uu, ss)?.0)) };
            let mut a = [0.0; 16];
            let hx = [steps.position, steps.position, steps.heading, steps.length];
            for j in 0..N_X {
                let (mut xp, mut xm) = (x, x);
                xp[j] += hx[j];
                xm[j] -= hx[j];
                let fp = f(&sim.with_reduced(y, xp)?, u, nominal)?;
                let fm = f(&sim.with_reduced(y, xm)?, u, nominal)?;
                for i in 0..N_X {
                    a[i * N_X + j] = (fp[i] - fm[i]) / (2.0 * hx[j]);
                }
            }
            let mut b = [0.0; 8];
            let hu = [steps.insertion, steps.curvature];
            for j in 0..N_U {
                let (mut up, mut um) = (u, u);
                up[j] += hu[j];
                um[j] -= hu[j];
                let fp = f(y, up, nominal)?;
                let fm = f(y, um, nominal)?;
                for i in 0..N_X {
                    b[i * N_U + j] = (fp[i] - fm[i]) / (2.0 * hu[j]);
                }
            }
            let mut v = [0.0; 8];
            let ha = [steps.insertion_error, steps.curvature_error * kmax];
            for j in 0..N_A {
                let (mut sp, mut sm) = (*nominal, *nominal);
                if j == 0 {
                    sp.insertion_error += ha[0];
                    sm.insertion_error -= ha[0];
                } else {
                    sp.curvature_error += ha[1];
                    sm.curvature_error -= ha[1];
                }
                let fp = f(y, u, &sp)?;
                let fm = f(y, u, &sm)?;
                for i in 0..N_X {
                    v[i * N_A + j] = (fp[i] - fm[i]) / (2.0 * ha[j]);
                }
            }
            // H at this stage's start state (H_0 … H_{T−1}); H_T is added below.
            let h = observation_jacobian(sim, y, world_sensor, &hx)?;
            Ok((a, b, v, h))
        })
        .collect();
    let mut lin = Linearization {
        stages: t_len,
        n_z,
        a: Vec::with_capacity(t_len * 16),
        b: Vec::with_capacity(t_len * 8),
        v: Vec::with_capacity(t_len * 8),
        s: vec![0.0; t_len * N_X * N_P],
        phi: vec![0.0; (t_len + 1) * N_X * N_P],
        h: Vec::with_capacity((t_len + 1) * n_z * N_X),
        hs: vec![0.0; (t_len + 1) * n_z * N_P],
        psi: Vec::new(),
        n_sources: 0,
        gamma: Vec::new(),
        omega: Vec::new(),
    };
    for r in per_stage {
        let (a, b, v, h) = r?;
        lin.a.extend(a);
        lin.b.extend(b);
        lin.v.extend(v);
        lin.h.extend(h);
    }
    let hx = [steps.position, steps.position, steps.heading, steps.length];
    lin.h.extend(observation_jacobian(sim, &states[t_len], world_sensor, &hx)?);

    // Whole-rollout sensitivities to the persistent parameters.
    let hp = [steps.log_parameter, steps.poisson_ratio, steps.log_parameter, steps.log_parameter];
    let rollouts: Vec<Result<(Vec<[f64; 4]>, Vec<Vec<f64>>)>> = (0..2 * N_P)
        .into_par_iter()
        .map(|k| {
            let (j, sign) = (k / 2, if k % 2 == 0 { 1.0 } else { -1.0 });
            let s = perturb_persistent(nominal, j, sign * hp[j]);
            let mut y = states[0].clone();
            let mut xs = vec![sim.reduced(&y)];
            let mut zs = vec![sim.observe(&y, world_sensor)];
            for &u in controls {
                y = sim.step_unclamped(&y, u, &s)?.0;
                xs.push(sim.reduced(&y));
                zs.push(sim.observe(&y, world_sensor));
            }
            Ok((xs, zs))
        })
        .collect();
    let rollouts: Vec<_> = rollouts.into_iter().collect::<Result<_>>()?;
    let mut psi = vec![0.0; (t_len + 1) * n_z * N_P];
    for j in 0..N_P {
        let ((xp, zp), (xm, zm)) = (&rollouts[2 * j], &rollouts[2 * j + 1]);
        for t in 0..=t_len {
            for i in 0..N_X {
                lin.phi[(t * N_X + i) * N_P + j] = (xp[t][i] - xm[t][i]) / (2.0 * hp[j]);
            }
            for i in 0..n_z {
                psi[(t * n_z + i) * N_P + j] = (zp[t][i] - zm[t][i]) / (2.0 * hp[j]);
            }
        }
    }
    // S_t = Φ_t − A_t Φ_{t−1} (stage t = 1 … T stored at t − 1).
    for t in 1..=t_len {
        for i in 0..N_X {
            for j in 0..N_P {
                let mut acc = lin.phi[(t * N_X + i) * N_P + j];
                for k in 0..N_X {
                    acc -= lin.a[((t - 1) * N_X + i) * N_X + k] * lin.phi[((t - 1) * N_X + k) * N_P + j];
                }
                lin.s[((t - 1) * N_X + i) * N_P + j] = acc;
            }
        }
    }
    // H^s_t = Ψ_t − H_t Φ_t: the observation's direct dependence on s_p (zero for the tissue sensor,
    // whose observation is part of x).
    if world_sensor {
        for t in 0..=t_len {
            for i in 0..n_z {
                for j in 0..N_P {
                    let mut acc = psi[(t * n_z + i) * N_P + j];
                    for k in 0..N_X {
                        acc -= lin.h[(t * n_z + i) * N_X + k] * lin.phi[(t * N_X + k) * N_P + j];
                    }
                    lin.hs[(t * n_z + i) * N_P + j] = acc;
                }
            }
        }
    }
    lin.psi = psi;
    if world_sensor {
        noise_responses(sim, states, controls, nominal, steps, &mut lin)?;
    }
    Ok(lin)
}

/// The reduced states and observations of one rollout, from its first stage on.
type Track = (Vec<[f64; 4]>, Vec<Vec<f64>>);

/// Γ and Ω of [`Linearization`]: central differences of rollouts perturbed in one noise source,
/// the initial reduced state from y*_0 (as [`Simulator::with_reduced`] perturbs it) and the
/// actuation errors of stage k + 1 from y*_k (only that stage's s_a moved). The entry lies on the
/// tissue boundary, so a tip-position component whose perturbation would leave the tissue is
/// differenced one-sidedly into it (no stage ever starts from a tip outside).
/// Cost: 2 · (n_x · T + n_a · T (T + 1) / 2) steps.
fn noise_responses(sim: &Simulator, states: &[State], controls: &[[f64; 2]], nominal: &Parameters, steps: &Steps, lin: &mut Linearization) -> Result<()> {
    let t_len = controls.len();
    let n_z = lin.n_z;
    let n_src = N_X + N_A * t_len;
    let kmax = sim.config().needle.max_curvature;
    let hx = [steps.position, steps.position, steps.heading, steps.length];
    let ha = [steps.insertion_error, steps.curvature_error * kmax];
    let x0 = sim.reduced(&states[0]);
    // (x_t, z_t) for t = first … T of the rollout with source `src` moved by `eps`.
    let perturbed = |src: usize, eps: f64| -> Result<Track> {
        let (first, mut y, mut s0) = if src < N_X {
            let mut x = x0;
            x[src] += eps;
            (0, sim.with_reduced(&states[0], x)?, *nominal)
        } else {
            let k = (src - N_X) / N_A;
            let mut s = *nominal;
            if (src - N_X).is_multiple_of(N_A) {
                s.insertion_error += eps;
            } else {
                s.curvature_error += eps;
            }
            (k, states[k].clone(), s)
        };
        let mut xs = vec![sim.reduced(&y)];
        let mut zs = vec![sim.observe(&y, true)];
        for &u in &controls[first..] {
            y = sim.step_unclamped(&y, u, &s0)?.0;
            s0 = *nominal;
            xs.push(sim.reduced(&y));
            zs.push(sim.observe(&y, true));
        }
        Ok((xs, zs))
    };
    let inside = |src: usize, eps: f64| -> bool {
        let mut p = [x0[0], x0[1]];
        p[src] += eps;
        sim.material_point(p).inside()
    };
    let step_of = |src: usize| if src < N_X { hx[src] } else { ha[(src - N_X) % N_A] };
    let results: Vec<Result<(usize, f64, Track, Track)>> = (0..n_src)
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
            let first = if src < N_X { 0 } else { (src - N_X) / N_A };
            Ok((first, hp - hm, perturbed(src, hp)?, perturbed(src, hm)?))
        })
        .collect();
    lin.n_sources = n_src;
    lin.gamma = vec![0.0; (t_len + 1) * n_src * N_X];
    lin.omega = vec![0.0; (t_len + 1) * n_src * n_z];
    for (src, r) in results.into_iter().enumerate() {
        let (first, width, (xp, zp), (xm, zm)) = r?;
        for (j, t) in (first..=t_len).enumerate() {
            for i in 0..N_X {
                lin.gamma[(t * n_src + src) * N_X + i] = (xp[j][i] - xm[j][i]) / width;
            }
            for i in 0..n_z {
                lin.omega[(t * n_src + src) * n_z + i] = (zp[j][i] - zm[j][i]) / width;
            }
        }
        // A stage's actuation error acts on the states after it, not on the one it starts from.
        if src >= N_X {
            for i in 0..N_X {
                lin.gamma[(first * n_src + src) * N_X + i] = 0.0;
            }
            for i in 0..n_z {
                lin.omega[(first * n_src + src) * n_z + i] = 0.0;
            }
        }
    }
    Ok(())
}

/// H_t = ∂h/∂x: exact for the tissue sensor ([I₂ 0 0]); central differences of the world
/// observation with the deformation held for the world sensor.
fn observation_jacobian(sim: &Simulator, y: &State, world: bool, hx: &[f64; 4]) -> Result<Vec<f64>> {
    if !world {
        return Ok(vec![1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0]);
    }
    let x = sim.reduced(y);
    let mut h = vec![0.0; 4 * N_X];
    for j in 0..N_X {
        let (mut xp, mut xm) = (x, x);
        xp[j] += hx[j];
        xm[j] -= hx[j];
        let zp = sim.observe(&sim.with_reduced(y, xp)?, true);
        let zm = sim.observe(&sim.with_reduced(y, xm)?, true);
        for i in 0..4 {
            h[i * N_X + j] = (zp[i] - zm[i]) / (2.0 * hx[j]);
        }
    }
    Ok(h)
}
