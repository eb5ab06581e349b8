//! What the rest of the pipeline reads of a state: the reduced state, the world pose, the
//! observation of each sensor (model §4).

use crate::mesh::Vec2;
use crate::sim::Simulator;
use crate::state::{Outcome, Snapshot, State, StepInfo};

use crate::error::{invalid, Result};

/// The two sensor models (model §4).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sensor {
    /// The tip registered to the surrounding anatomy: z = P_tip, H = [I₂ 0 0].
    Tissue,
    /// Raw image coordinates of the tip and of the target centre: z = (φ(P_tip), φ(target)).
    World,
}

impl Sensor {
    pub const NAMES: [&'static str; 2] = ["tissue", "world"];

    /// The size of z.
    pub fn dimension(self) -> usize {
        match self {
            Sensor::Tissue => 2,
            Sensor::World => 4,
        }
    }

    pub fn from_name(name: &str) -> Result<Self> {
        match name {
            "tissue" => Ok(Sensor::Tissue),
            "world" => Ok(Sensor::World),
            other => Err(invalid(
                "sensor",
                format!("expected 'tissue' or 'world', got {other:?}"),
            )),
        }
    }
}

impl Simulator {
    /// Reduced state x = (P_tip, Θ, L) in the tissue frame (model §4).
    pub fn reduced(&self, y: &State) -> [f64; 4] {
        let p = y.tip().pos;
        [p[0], p[1], y.heading, y.inserted_length]
    }

    /// World tip pose (φ(P_tip), heading of F̄τ).
    pub fn tip_pose(&self, y: &State) -> [f64; 3] {
        let tip = y.tip();
        let w = self.world(&y.displacements, tip);
        [w[0], w[1], self.world_heading(&y.displacements, tip, y.heading)]
    }

    /// Noise-free observation: tissue sensor (P_tip, 2 values) or world sensor (φ(P_tip) and
    /// φ(target centre), 4 values).
    pub fn observe(&self, y: &State, sensor: Sensor) -> Vec<f64> {
        let tip = y.tip();
        if sensor == Sensor::Tissue {
            return tip.pos.to_vec();
        }
        let a = self.world(&y.displacements, tip);
        let b = self.world(&y.displacements, &self.target_center);
        vec![a[0], a[1], b[0], b[1]]
    }

    /// World positions of all nodes.
    pub fn deformed_nodes(&self, y: &State) -> Vec<Vec2> {
        let u = &y.displacements;
        self.mesh()
            .nodes
            .iter()
            .enumerate()
            .map(|(i, p)| {
                if u.is_empty() {
                    *p
                } else {
                    [p[0] + u[2 * i], p[1] + u[2 * i + 1]]
                }
            })
            .collect()
    }

    /// World positions of material points (obstacle vertices, the target) under the state's U.
    pub fn world_points(&self, y: &State, points: &[Vec2]) -> Vec<Vec2> {
        points
            .iter()
            .map(|&q| self.world(&y.displacements, &self.material_point(q)))
            .collect()
    }

    /// How the state stands against the task (model §7): the project's one success rule.
    pub fn outcome(&self, y: &State) -> Outcome {
        Outcome {
            collided: y.collided,
            collision: y.collision,
            exited: y.exited,
            in_target: self.config.target.contains(y.tip().pos),
            reached: y.reached,
        }
    }

    /// The state with what a user reads of it (world pose, outcome, the step that made it).
    pub fn snapshot(&self, y: State, step: Option<StepInfo>) -> Snapshot {
        let u = &y.displacements;
        Snapshot {
            n_nodes: self.mesh().nodes.len(),
            tip_pose: self.tip_pose(&y),
            shaft_world: y.shaft.iter().map(|p| self.world(u, p)).collect(),
            outcome: self.outcome(&y),
            step,
            state: y,
        }
    }
}
