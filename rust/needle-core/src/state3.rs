//! The 3-D simulator's state (model §14), what a user reads of it and its binary codec: the
//! counterpart of `state`, with a tip frame in SO(3) for the heading.

use crate::error::{invalid, Result};
use crate::needle3::{is_rotation, Frame};
use crate::state::{seal, unseal, Outcome, Partial};
use crate::tet::Vec3;
use crate::tissue3::MaterialPoint3;
use std::sync::Arc;

/// Full 3-D simulator state. Cheap to clone: the displacement field is shared.
#[derive(Debug, Clone, PartialEq)]
pub struct State3 {
    /// Fingerprint of the simulator that made it.
    pub sim_id: u64,
    /// U (x0, y0, z0, x1, …), mm; empty in rigid mode.
    pub displacements: Arc<Vec<f64>>,
    /// Shaft P_0 … P_k in material coordinates, one point per stage.
    pub shaft: Vec<MaterialPoint3>,
    /// Material arc length of each cut, mm.
    pub cuts: Vec<f64>,
    /// R, the tip frame in the material frame (τ = R e3).
    pub frame: Frame,
    /// L, inserted length, mm.
    pub inserted_length: f64,
    pub stage: usize,
    pub collided: bool,
    /// First obstacle hit and the stage whose cut hit it.
    pub collision: Option<(usize, usize)>,
    pub exited: bool,
    pub reached: bool,
    /// Set on a planner's state whose field is exact only on a growing band (model §11), as in
    /// 2-D: the core steps it only on that band and rebuilds the full field for anything else.
    pub partial: Option<Arc<Partial>>,
}

impl State3 {
    pub fn tip(&self) -> &MaterialPoint3 {
        self.shaft.last().expect("a state always has its entry point")
    }

    /// What every state satisfies whatever made it (checked on decoding).
    pub fn check_invariants(&self) -> Result<()> {
        let bad = |why: &str| Err(invalid("state", format!("inconsistent state ({why})")));
        if self.shaft.is_empty() || self.cuts.len() + 1 != self.shaft.len() || self.stage != self.cuts.len() {
            return bad("shaft, cuts and stage do not agree");
        }
        if !self.inserted_length.is_finite() || !self.frame.iter().all(|v| v.is_finite()) {
            return bad("frame or inserted length not finite");
        }
        if !is_rotation(&self.frame, 1e-9) {
            return bad("the tip frame is not a rotation");
        }
        if !self.displacements.iter().all(|v| v.is_finite()) || !self.cuts.iter().all(|v| v.is_finite()) {
            return bad("non-finite displacement or cut");
        }
        if !self
            .shaft
            .iter()
            .all(|p| p.pos.iter().chain(&p.weights).all(|v| v.is_finite()))
        {
            return bad("non-finite shaft point");
        }
        if self.collided != self.collision.is_some() {
            return bad("collision flag without its record");
        }
        Ok(())
    }
}

/// What a 3-D step did besides the new state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepInfo3 {
    /// The control applied (δ, c1, c2) after clamping.
    pub control: [f64; 3],
    pub clamped: bool,
}

/// A 3-D state with what a user reads of it, computed once when it is made.
#[derive(Debug, Clone, PartialEq)]
pub struct Snapshot3 {
    pub state: State3,
    pub step: Option<StepInfo3>,
    pub n_nodes: usize,
    /// φ(P_tip), mm.
    pub tip_world: Vec3,
    /// The world direction of the channel at the tip, F̄τ / |F̄τ|.
    pub direction_world: Vec3,
    /// φ(P_0) … φ(P_k).
    pub shaft_world: Vec<Vec3>,
    pub outcome: Outcome,
}

const MAGIC: &[u8; 8] = b"needle\x003";
const VERSION: u64 = 1;
/// Words before the variable-length parts: version, sim id, stage, L, flags, collision obstacle
/// and stage, n_nodes, |U|, shaft points, control (3), frame (9), tip (3), direction (3).
const HEADER_WORDS: usize = 28;
/// Per shaft point: position (3), element, weights (4), world position (3), and a cut.
const WORDS_PER_POINT: u64 = 12;

impl Snapshot3 {
    /// Little-endian encoding with a magic, a version and an FNV-1a checksum over everything.
    pub fn encode(&self) -> Vec<u8> {
        debug_assert!(
            self.state.partial.is_none(),
            "a partial state's field is not all there to encode"
        );
        let y = &self.state;
        let flags = y.collided as u64
            | (y.exited as u64) << 1
            | (y.reached as u64) << 2
            | (y.collision.is_some() as u64) << 3
            | (self.step.is_some() as u64) << 4
            | (self.step.is_some_and(|s| s.clamped) as u64) << 5
            | (self.outcome.in_target as u64) << 6;
        let (ci, cs) = y.collision.unwrap_or((0, 0));
        let control = self.step.map_or([0.0; 3], |s| s.control);
        let mut w: Vec<u64> = vec![
            VERSION,
            y.sim_id,
            y.stage as u64,
            y.inserted_length.to_bits(),
            flags,
            ci as u64,
            cs as u64,
            self.n_nodes as u64,
            y.displacements.len() as u64,
            y.shaft.len() as u64,
        ];
        w.extend(control.map(f64::to_bits));
        w.extend(y.frame.iter().map(|x| x.to_bits()));
        w.extend(self.tip_world.map(f64::to_bits));
        w.extend(self.direction_world.map(f64::to_bits));
        debug_assert_eq!(w.len(), HEADER_WORDS);
        w.extend(y.displacements.iter().map(|x| x.to_bits()));
        for p in &y.shaft {
            w.extend(p.pos.map(f64::to_bits));
            w.push(p.element as u64);
            w.extend(p.weights.map(f64::to_bits));
        }
        w.extend(y.cuts.iter().map(|x| x.to_bits()));
        w.extend(self.shaft_world.iter().flat_map(|p| p.map(f64::to_bits)));
        seal(MAGIC, &w)
    }

    /// Reads what [`encode`](Self::encode) wrote; every length is checked before allocating.
    pub fn decode(bytes: &[u8]) -> Result<Self> {
        let bad = |why: &str| invalid("state", format!("not a valid encoded 3-D needle state ({why})"));
        let w = unseal(bytes, MAGIC, HEADER_WORDS, VERSION, bad)?;
        let f = f64::from_bits;
        let (n_nodes, n_u, n_s) = (w[7], w[8], w[9]);
        // One cut fewer than points.
        let expected = n_s
            .checked_mul(WORDS_PER_POINT)
            .and_then(|s| s.checked_add(n_u))
            .and_then(|s| s.checked_add(HEADER_WORDS as u64 - 1));
        if n_s == 0 || expected != Some(w.len() as u64) {
            return Err(bad("lengths do not match the data"));
        }
        let (n_u, n_s) = (n_u as usize, n_s as usize);
        let flags = w[4];
        if flags >> 7 != 0 {
            return Err(bad("unknown flags"));
        }
        let mut at = HEADER_WORDS;
        let displacements: Vec<f64> = w[at..at + n_u].iter().map(|&x| f(x)).collect();
        at += n_u;
        let mut shaft = Vec::with_capacity(n_s);
        for b in w[at..at + 8 * n_s].chunks_exact(8) {
            shaft.push(MaterialPoint3 {
                pos: [f(b[0]), f(b[1]), f(b[2])],
                element: u32::try_from(b[3]).map_err(|_| bad("element index out of range"))?,
                weights: [f(b[4]), f(b[5]), f(b[6]), f(b[7])],
            });
        }
        at += 8 * n_s;
        let cuts: Vec<f64> = w[at..at + n_s - 1].iter().map(|&x| f(x)).collect();
        at += n_s - 1;
        let shaft_world: Vec<Vec3> = w[at..]
            .chunks_exact(3)
            .map(|c| [f(c[0]), f(c[1]), f(c[2])])
            .collect();
        let step = (flags & 16 != 0).then(|| StepInfo3 {
            control: [f(w[10]), f(w[11]), f(w[12])],
            clamped: flags & 32 != 0,
        });
        let frame = Frame::from_iterator(w[13..22].iter().map(|&x| f(x)));
        let state = State3 {
            sim_id: w[1],
            displacements: Arc::new(displacements),
            shaft,
            cuts,
            frame,
            inserted_length: f(w[3]),
            stage: usize::try_from(w[2]).map_err(|_| bad("stage out of range"))?,
            collided: flags & 1 != 0,
            exited: flags & 2 != 0,
            reached: flags & 4 != 0,
            collision: (flags & 8 != 0).then_some((w[5] as usize, w[6] as usize)),
            partial: None,
        };
        let n_nodes = usize::try_from(n_nodes).map_err(|_| bad("node count out of range"))?;
        if !(n_u == 0 || Some(n_u) == n_nodes.checked_mul(3)) {
            return Err(bad("displacement field does not match the node count"));
        }
        state.check_invariants()?;
        let outcome = Outcome {
            collided: state.collided,
            collision: state.collision,
            exited: state.exited,
            in_target: flags & 64 != 0,
            reached: state.reached,
        };
        Ok(Self {
            state,
            step,
            n_nodes,
            tip_world: [f(w[22]), f(w[23]), f(w[24])],
            direction_world: [f(w[25]), f(w[26]), f(w[27])],
            shaft_world,
            outcome,
        })
    }
}
