//! The checkpoint format: everything that decides what a run does next,
//! serialised as a version byte followed by postcard. Older versions are
//! still read, so that a run checkpointed by an older server resumes.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use super::StopReason;
use crate::engine::EngineError;
use crate::engine::rng::Rng;

/// Everything that decides what a run does next. Serialised as a checkpoint.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainingState {
    pub theta: Vec<f64>,
    /// g: the last gradient estimate (empty before the first one).
    pub gradient: Vec<f64>,
    /// h: the conjugate search direction.
    pub direction: Vec<f64>,
    pub rng: Rng,
    pub updates: u64,
    pub steps_during_learning: u64,
    pub gradient_evaluations: u64,
    /// b measured by the previous estimate (`previous` baseline).
    pub previous_baseline: f64,
    /// Low-pass filtered b (`filtered` baseline); `None` before the first.
    pub filtered_baseline: Option<f64>,
    /// Per-update average rewards kept for the convergence test (2 windows).
    pub reward_history: VecDeque<f64>,
    pub stopped: Option<StopReason>,
    /// Adam's first then second moment estimates (empty for CONJPOMDP).
    pub moments: Vec<f64>,
    /// OLPOMDP with mixed teams: (previous, filtered) baseline of each team
    /// size, whose rewards differ in scale (empty otherwise).
    pub team_baselines: Vec<(f64, Option<f64>)>,
    /// PPO with `"baseline": "critic"`: the value network's parameters and
    /// Adam's first then second moments for them (empty otherwise).
    pub critic: Vec<f64>,
    pub critic_moments: Vec<f64>,
}

/// Version 1 states (before `moments`), still read so that checkpoints
/// written by an older server resume.
#[derive(Deserialize)]
struct TrainingStateV1 {
    theta: Vec<f64>,
    gradient: Vec<f64>,
    direction: Vec<f64>,
    rng: Rng,
    updates: u64,
    steps_during_learning: u64,
    gradient_evaluations: u64,
    previous_baseline: f64,
    filtered_baseline: Option<f64>,
    reward_history: VecDeque<f64>,
    stopped: Option<StopReason>,
}

/// Version tag in front of serialised states; bump on any layout change.
const STATE_VERSION: u8 = 4;

impl TrainingState {
    /// The update that produced a non-finite number when the run stopped
    /// [`StopReason::Diverged`]: the one after the last counted update.
    pub fn diverged_at_update(&self) -> Option<u64> {
        (self.stopped == Some(StopReason::Diverged)).then_some(self.updates + 1)
    }

    pub fn to_bytes(&self) -> Vec<u8> {
        let mut out = vec![STATE_VERSION];
        // Serialising plain data into a Vec cannot fail.
        out.extend(postcard::to_allocvec(self).unwrap_or_default());
        out
    }

    pub fn from_bytes(bytes: &[u8]) -> Result<TrainingState, EngineError> {
        let bad = |e: postcard::Error| EngineError::BadCheckpoint(format!("cannot decode training state: {e}"));
        match bytes.split_first() {
            Some((&STATE_VERSION, body)) => postcard::from_bytes(body).map_err(bad),
            // Versions 3 and 2 lack only trailing vectors (the critic's two;
            // before them `team_baselines`), which empty ones (one zero byte
            // each) supply.
            Some((3, body)) => postcard::from_bytes(&[body, &[0, 0]].concat()).map_err(bad),
            Some((2, body)) => postcard::from_bytes(&[body, &[0, 0, 0]].concat()).map_err(bad),
            Some((1, body)) => {
                let v1: TrainingStateV1 = postcard::from_bytes(body).map_err(bad)?;
                Ok(TrainingState {
                    theta: v1.theta,
                    gradient: v1.gradient,
                    direction: v1.direction,
                    rng: v1.rng,
                    updates: v1.updates,
                    steps_during_learning: v1.steps_during_learning,
                    gradient_evaluations: v1.gradient_evaluations,
                    previous_baseline: v1.previous_baseline,
                    filtered_baseline: v1.filtered_baseline,
                    reward_history: v1.reward_history,
                    stopped: v1.stopped,
                    moments: Vec::new(),
                    team_baselines: Vec::new(),
                    critic: Vec::new(),
                    critic_moments: Vec::new(),
                })
            }
            Some((v, _)) => Err(EngineError::BadCheckpoint(format!("unknown training state version {v}"))),
            None => Err(EngineError::BadCheckpoint("empty training state".into())),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Version-1, 2 and 3 checkpoints (written before Adam's moments, the
    /// per-team baselines and the critic existed) still resume: their bytes
    /// are the next version's without its trailing empty vectors.
    #[test]
    fn older_state_versions_are_read() {
        let mut rng = Rng::new(4, 0);
        let state = TrainingState {
            theta: vec![0.5, -1.0],
            gradient: vec![0.1, 0.2],
            direction: vec![0.3, 0.4],
            rng: rng.clone(),
            updates: 7,
            steps_during_learning: 700,
            gradient_evaluations: 30,
            previous_baseline: -0.5,
            filtered_baseline: Some(-0.4),
            reward_history: VecDeque::from(vec![0.1, 0.2]),
            stopped: None,
            moments: Vec::new(),
            team_baselines: Vec::new(),
            critic: Vec::new(),
            critic_moments: Vec::new(),
        };
        let mut v3 = state.to_bytes();
        assert_eq!((v3.pop(), v3.pop()), (Some(0), Some(0)), "two empty critic vectors are two zero bytes");
        v3[0] = 3;
        assert_eq!(TrainingState::from_bytes(&v3).ok(), Some(state.clone()));
        let mut v2 = v3.clone();
        assert_eq!(v2.pop(), Some(0), "an empty team_baselines vector is one zero byte");
        v2[0] = 2;
        assert_eq!(TrainingState::from_bytes(&v2).ok(), Some(state.clone()));
        let mut v1 = v2.clone();
        assert_eq!(v1.pop(), Some(0), "an empty moments vector is one zero byte");
        v1[0] = 1;
        assert_eq!(TrainingState::from_bytes(&v1).ok(), Some(state.clone()));
        rng.next_u64();
        assert_eq!(TrainingState::from_bytes(&state.to_bytes()).ok(), Some(state));
    }
}
