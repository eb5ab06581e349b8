//! The uncertain parameters s = (s_p, s_a) and their distribution (model §3, §4).

use crate::error::{invalid, Result};

/// Names of the uncertain parameters s = (s_p, s_a), in array order.
pub const PARAMETER_NAMES: [&str; 6] = [
    "youngs_modulus",
    "poisson_ratio",
    "friction",
    "cutting_force",
    "insertion_error",
    "curvature_error",
];

/// Actual values of the uncertain parameters (not deviations).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Parameters {
    /// E, MPa.
    pub youngs_modulus: f64,
    /// ν, plane strain.
    pub poisson_ratio: f64,
    /// μ_f, friction force per unit shaft length, N/mm².
    pub friction: f64,
    /// F_c, tip cutting force, N/mm.
    pub cutting_force: f64,
    /// e_δ, relative insertion error of this stage.
    pub insertion_error: f64,
    /// e_κ, curvature error of this stage, 1/mm.
    pub curvature_error: f64,
}

impl Parameters {
    pub fn to_array(&self) -> [f64; 6] {
        [
            self.youngs_modulus,
            self.poisson_ratio,
            self.friction,
            self.cutting_force,
            self.insertion_error,
            self.curvature_error,
        ]
    }

    pub fn from_slice(s: &[f64]) -> Result<Self> {
        if s.len() != 6 {
            return Err(invalid(
                "s",
                format!("expected {} parameters {:?}, got {}", 6, PARAMETER_NAMES, s.len()),
            ));
        }
        let p = Self {
            youngs_modulus: s[0],
            poisson_ratio: s[1],
            friction: s[2],
            cutting_force: s[3],
            insertion_error: s[4],
            curvature_error: s[5],
        };
        p.validate()?;
        Ok(p)
    }

    pub fn validate(&self) -> Result<()> {
        let a = self.to_array();
        for (name, v) in PARAMETER_NAMES.iter().zip(a) {
            if !v.is_finite() {
                return Err(invalid(format!("s.{name}"), format!("must be finite, got {v}")));
            }
        }
        let check = |ok: bool, name: &str, what: &str, v: f64| {
            if ok {
                Ok(())
            } else {
                Err(invalid(format!("s.{name}"), format!("{what}, got {v}")))
            }
        };
        check(
            self.youngs_modulus > 0.0,
            "youngs_modulus",
            "must be > 0",
            self.youngs_modulus,
        )?;
        check(
            self.poisson_ratio > -1.0 && self.poisson_ratio < 0.5,
            "poisson_ratio",
            "must be in (-1, 0.5)",
            self.poisson_ratio,
        )?;
        check(self.friction >= 0.0, "friction", "must be >= 0", self.friction)?;
        check(
            self.cutting_force >= 0.0,
            "cutting_force",
            "must be >= 0",
            self.cutting_force,
        )?;
        check(
            self.insertion_error > -1.0,
            "insertion_error",
            "must be > -1",
            self.insertion_error,
        )
    }
}

/// Number of persistent parameters s_p and of per-stage actuation errors s_a.
pub const N_PERSISTENT: usize = 4;
pub const N_ACTUATION: usize = 2;

/// The persistent parameters as the linear model sees them (columns of S, H^s; rows of Φ's
/// parameter axis): log space where marked, so their effects are closer to linear (model §4).
pub const PERSISTENT_NAMES: [&str; N_PERSISTENT] = [
    "ln_youngs_modulus",
    "poisson_ratio",
    "ln_friction",
    "ln_cutting_force",
];

/// The per-stage actuation errors (columns of V).
pub const ACTUATION_NAMES: [&str; N_ACTUATION] = ["insertion_error", "curvature_error"];

impl Parameters {
    /// s with its persistent part moved by `eps` along coordinate `j` of [`PERSISTENT_NAMES`]
    /// (a relative change for E, μ_f, F_c; an absolute one for ν).
    pub fn with_persistent_step(&self, j: usize, eps: f64) -> Self {
        let mut p = *self;
        match j {
            0 => p.youngs_modulus *= eps.exp(),
            1 => p.poisson_ratio += eps,
            2 => p.friction *= eps.exp(),
            _ => p.cutting_force *= eps.exp(),
        }
        p
    }

    /// s with actuation error `j` of [`ACTUATION_NAMES`] moved by `eps`.
    pub fn with_actuation_step(&self, j: usize, eps: f64) -> Self {
        let mut p = *self;
        if j == 0 {
            p.insertion_error += eps;
        } else {
            p.curvature_error += eps;
        }
        p
    }
}

/// Names of the [`Uncertainty`] fields, in the scene's `[uncertainty]` table.
pub const UNCERTAINTY_NAMES: [&str; 9] = [
    "log_sigma_youngs_modulus",
    "sigma_poisson_ratio",
    "log_sigma_friction",
    "log_sigma_cutting_force",
    "sigma_insertion",
    "sigma_curvature",
    "imaging_noise",
    "initial_position",
    "initial_heading",
];

/// Standard deviations of the uncertainty model (model §3); log-spreads for E, μ_f, F_c.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Uncertainty {
    pub log_sigma_youngs_modulus: f64,
    pub sigma_poisson_ratio: f64,
    pub log_sigma_friction: f64,
    pub log_sigma_cutting_force: f64,
    /// e_δ, relative.
    pub sigma_insertion: f64,
    /// e_κ, 1/mm.
    pub sigma_curvature: f64,
    /// Per coordinate, mm.
    pub imaging_noise: f64,
    /// Initial tip position, per coordinate, mm.
    pub initial_position: f64,
    /// Initial heading, rad.
    pub initial_heading: f64,
}

impl Uncertainty {
    pub fn to_array(&self) -> [f64; 9] {
        [
            self.log_sigma_youngs_modulus,
            self.sigma_poisson_ratio,
            self.log_sigma_friction,
            self.log_sigma_cutting_force,
            self.sigma_insertion,
            self.sigma_curvature,
            self.imaging_noise,
            self.initial_position,
            self.initial_heading,
        ]
    }

    /// From values in [`UNCERTAINTY_NAMES`] order; every spread finite and >= 0.
    pub fn from_array(a: [f64; 9]) -> Result<Self> {
        for (name, v) in UNCERTAINTY_NAMES.iter().zip(a) {
            if !(v.is_finite() && v >= 0.0) {
                return Err(invalid(
                    format!("uncertainty.{name}"),
                    format!("must be finite and >= 0, got {v}"),
                ));
            }
        }
        Ok(Self {
            log_sigma_youngs_modulus: a[0],
            sigma_poisson_ratio: a[1],
            log_sigma_friction: a[2],
            log_sigma_cutting_force: a[3],
            sigma_insertion: a[4],
            sigma_curvature: a[5],
            imaging_noise: a[6],
            initial_position: a[7],
            initial_heading: a[8],
        })
    }
}

/// Names of the 3-D needle's uncertain parameters (model §14), in array order: the persistent
/// four, the relative insertion error and the curvature error's two components in the tip's
/// normal plane (along R e1 and R e2, 1/mm).
pub const PARAMETER_NAMES_3: [&str; 7] = [
    "youngs_modulus",
    "poisson_ratio",
    "friction",
    "cutting_force",
    "insertion_error",
    "curvature_error_1",
    "curvature_error_2",
];

/// Actual values of the 3-D needle's uncertain parameters: those of the 2-D needle, whose
/// `curvature_error` is the component along R e1, and the one along R e2. In 3-D the friction is a
/// force per unit shaft length (N/mm) and the cutting force a force (N).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Parameters3 {
    pub common: Parameters,
    /// e_k2, 1/mm.
    pub curvature_error_2: f64,
}

impl Parameters3 {
    pub fn to_array(&self) -> [f64; 7] {
        let a = self.common.to_array();
        [a[0], a[1], a[2], a[3], a[4], a[5], self.curvature_error_2]
    }

    pub fn from_slice(s: &[f64]) -> Result<Self> {
        if s.len() != 7 {
            return Err(invalid(
                "s",
                format!(
                    "expected {} parameters {:?}, got {}",
                    7,
                    PARAMETER_NAMES_3,
                    s.len()
                ),
            ));
        }
        let p = Self {
            common: Parameters {
                youngs_modulus: s[0],
                poisson_ratio: s[1],
                friction: s[2],
                cutting_force: s[3],
                insertion_error: s[4],
                curvature_error: s[5],
            },
            curvature_error_2: s[6],
        };
        p.validate()?;
        Ok(p)
    }

    pub fn validate(&self) -> Result<()> {
        if !self.curvature_error_2.is_finite() {
            return Err(invalid(
                "s.curvature_error_2",
                format!("must be finite, got {}", self.curvature_error_2),
            ));
        }
        self.common.validate().map_err(|e| match e {
            crate::CoreError::InvalidInput { field, message } if field == "s.curvature_error" => {
                crate::CoreError::InvalidInput {
                    field: "s.curvature_error_1".into(),
                    message,
                }
            }
            other => other,
        })
    }

    /// s with its persistent part moved by `eps` along coordinate `j`, as in 2-D.
    pub fn with_persistent_step(&self, j: usize, eps: f64) -> Self {
        Self {
            common: self.common.with_persistent_step(j, eps),
            ..*self
        }
    }

    /// s with actuation error `j` of (e_δ, e_k1, e_k2) moved by `eps`.
    pub fn with_actuation_step(&self, j: usize, eps: f64) -> Self {
        let mut p = *self;
        match j {
            0 | 1 => p.common = self.common.with_actuation_step(j, eps),
            _ => p.curvature_error_2 += eps,
        }
        p
    }

    /// (e_k1, e_k2), 1/mm.
    pub fn curvature_error(&self) -> [f64; 2] {
        [self.common.curvature_error, self.curvature_error_2]
    }
}
