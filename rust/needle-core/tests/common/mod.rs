#![allow(dead_code)]
use needle_core::collision::{Polygon, Target};
use needle_core::{NeedleConfig, Parameters, SceneConfig};

/// The steering-side prototype's scene (model §4): 100 × 80 mm, far edge fixed, entry at the
/// middle of the near edge heading +x.
pub fn prototype_scene(e: f64, element_size: f64) -> SceneConfig {
    SceneConfig {
        tissue: vec![[0.0, 0.0], [100.0, 0.0], [100.0, 80.0], [0.0, 80.0]],
        element_size,
        fixed_edges: vec![1],
        needle: NeedleConfig {
            entry: [0.0, 40.0],
            heading: 0.0,
            max_curvature: 1.0 / 60.0,
            insertion_min: 0.5,
            insertion_max: 4.0,
            kernel_radius: 2.0,
        },
        nominal: Parameters {
            youngs_modulus: e,
            poisson_ratio: 0.45,
            friction: 0.002,
            cutting_force: 0.05,
            insertion_error: 0.0,
            curvature_error: 0.0,
        },
        obstacles: vec![Polygon::new(&[
            [40.0, 60.0],
            [50.0, 60.0],
            [50.0, 70.0],
            [40.0, 70.0],
        ])],
        target: Target::Disc {
            center: [80.0, 40.0],
            radius: 2.0,
        },
        uncertainty: Default::default(),
    }
}

/// 32 stages of 2 mm with an S-shaped curvature sequence.
pub fn s_curve() -> Vec<[f64; 2]> {
    (0..32).map(|t| [2.0, if t < 16 { 1.0 } else { -1.0 }]).collect()
}
