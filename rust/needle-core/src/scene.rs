//! The scene as the simulator takes it (model §3): tissue, needle, nominal parameters, obstacles,
//! target and uncertainty, and the fingerprint that ties states to the simulator that made them.

use crate::collision::{Polygon, Target};
use crate::error::{check_finite, invalid, Result};
use crate::mesh::Vec2;
use crate::params::{Parameters, Uncertainty};

/// The needle's fixed properties.
#[derive(Debug, Clone, PartialEq)]
pub struct NeedleConfig {
    /// Entry point on the tissue boundary (reference = world at rest), mm.
    pub entry: Vec2,
    /// Entry heading, rad from +x.
    pub heading: f64,
    /// κ_max, 1/mm.
    pub max_curvature: f64,
    /// [δ_min, δ_max], insertion length per stage, mm.
    pub insertion_min: f64,
    pub insertion_max: f64,
    /// r_c, radius of the kernel that spreads the cutting force and averages F, mm.
    pub kernel_radius: f64,
}

/// Everything the simulator needs of a scene (validated on the Python side, checked again here).
#[derive(Debug, Clone, PartialEq)]
pub struct SceneConfig {
    pub tissue: Vec<Vec2>,
    pub element_size: f64,
    /// Indices i of tissue edges (vertex i → i+1) whose nodes are fixed.
    pub fixed_edges: Vec<usize>,
    pub needle: NeedleConfig,
    pub nominal: Parameters,
    pub obstacles: Vec<Polygon>,
    pub target: Target,
    /// The distribution of s, the initial tip pose and the imaging noise (Monte Carlo draws from it).
    pub uncertainty: Uncertainty,
}

impl Default for Uncertainty {
    /// The prototype's spreads (model §3).
    fn default() -> Self {
        Self {
            log_sigma_youngs_modulus: 0.2,
            sigma_poisson_ratio: 0.0,
            log_sigma_friction: 0.25,
            log_sigma_cutting_force: 0.25,
            sigma_insertion: 0.05,
            sigma_curvature: 0.002,
            imaging_noise: 0.5,
            initial_position: 0.3,
            initial_heading: 1f64.to_radians(),
        }
    }
}

impl SceneConfig {
    /// Rejects what the simulator cannot run, naming the field.
    pub fn validate(&self) -> Result<()> {
        check_finite(
            "tissue.polygon",
            &self.tissue.iter().flatten().copied().collect::<Vec<_>>(),
        )?;
        self.nominal.validate()?;
        Uncertainty::from_array(self.uncertainty.to_array())?;
        let nd = &self.needle;
        check_finite(
            "needle",
            &[
                nd.entry[0],
                nd.entry[1],
                nd.heading,
                nd.max_curvature,
                nd.insertion_min,
                nd.insertion_max,
                nd.kernel_radius,
            ],
        )?;
        // Finite (checked above): `<=` rejects what `!(>)` would.
        if nd.max_curvature <= 0.0 {
            return Err(invalid("needle.max_curvature", "must be > 0"));
        }
        if !(nd.insertion_min > 0.0 && nd.insertion_min <= nd.insertion_max) {
            return Err(invalid(
                "needle.insertion_min",
                "must be > 0 and <= needle.insertion_max",
            ));
        }
        if nd.kernel_radius <= 0.0 {
            return Err(invalid("needle.kernel_radius", "must be > 0"));
        }
        let n = self.tissue.len();
        if let Some(&e) = self.fixed_edges.iter().find(|&&e| e >= n) {
            return Err(invalid(
                "tissue.fixed_edges",
                format!("edge {e} does not exist ({n} edges)"),
            ));
        }
        for (i, o) in self.obstacles.iter().enumerate() {
            check_finite(
                &format!("obstacles[{i}].polygon"),
                &o.vertices().iter().flatten().copied().collect::<Vec<_>>(),
            )?;
        }
        Ok(())
    }

    /// Every number of the scene as 64-bit words, for the simulator's fingerprint: two scenes that
    /// differ in anything (another target polygon, another spread) give other words.
    pub fn fingerprint_words(&self) -> Vec<u64> {
        let points = |p: &[Vec2]| -> Vec<u64> {
            let mut w = vec![p.len() as u64];
            w.extend(p.iter().flat_map(|q| [q[0].to_bits(), q[1].to_bits()]));
            w
        };
        let mut w = points(&self.tissue);
        w.push(self.element_size.to_bits());
        w.push(self.fixed_edges.len() as u64);
        w.extend(self.fixed_edges.iter().map(|&e| e as u64));
        let nd = &self.needle;
        w.extend(
            [
                nd.entry[0],
                nd.entry[1],
                nd.heading,
                nd.max_curvature,
                nd.insertion_min,
                nd.insertion_max,
                nd.kernel_radius,
            ]
            .map(f64::to_bits),
        );
        w.extend(self.nominal.to_array().map(f64::to_bits));
        w.push(self.obstacles.len() as u64);
        for o in &self.obstacles {
            w.extend(points(&o.vertices()));
        }
        match &self.target {
            Target::Disc { center, radius } => {
                w.extend([0, center[0].to_bits(), center[1].to_bits(), radius.to_bits()])
            }
            Target::Polygon(p) => {
                w.push(1);
                w.extend(points(&p.vertices()));
            }
        }
        w.extend(self.uncertainty.to_array().map(f64::to_bits));
        w
    }
}

/// FNV-1a over 64-bit words: the simulator fingerprint and the state codec's checksum. Any change of
/// one byte changes the hash (each step is a bijection of the running value).
pub(crate) fn fnv(words: impl IntoIterator<Item = u64>) -> u64 {
    fnv_bytes(words.into_iter().flat_map(u64::to_le_bytes))
}

pub(crate) fn fnv_bytes(bytes: impl IntoIterator<Item = u8>) -> u64 {
    let mut h: u64 = 0xcbf29ce484222325;
    for b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x100000001b3);
    }
    h
}
