//! What a run is asked to do (the spec's `optimizer` field) and what it
//! reports: the method, its settings, the stop criteria, and the learning
//! curve's points.

use serde::{Deserialize, Serialize};

/// How a run turns gradient estimates into policy updates.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// The thesis's: conjugate directions with a GSEARCH line search.
    #[default]
    Conjpomdp,
    /// Adam (Kingma & Ba) ascent on each GPOMDP estimate: one estimate per
    /// update, no line search.
    Adam,
    /// OLPOMDP: GPOMDP's online form, theta moves after every time step by
    /// `learning_rate` (r - b) z; one policy update is T such steps.
    Olpomdp,
    /// PPO (Schulman et al.): each simulation feeds `ppo.epochs` passes of
    /// `ppo.minibatches` Adam steps on the clipped surrogate.
    Ppo,
}

fn one() -> usize {
    1
}

fn default_learning_rate() -> f64 {
    0.01
}

/// Settings of the search (spec field `optimizer`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct OptimizerSettings {
    #[serde(default)]
    pub method: Method,
    /// Independent simulations of T steps averaged into every gradient
    /// estimate, each from its own seed (drawn in order from the run's
    /// generator, so the result does not depend on the thread count).
    #[serde(default = "one")]
    pub rollouts: usize,
    /// Adam's step size, or OLPOMDP's per-step one (ignored by `conjpomdp`).
    #[serde(default = "default_learning_rate")]
    pub learning_rate: f64,
    /// s0: the first trial step of every line search.
    pub initial_step: f64,
    /// epsilon: stop when ||Delta||^2 < epsilon; also GSEARCH's resolution.
    pub gradient_tolerance: f64,
    pub max_updates: u64,
    /// Bracketing evaluations per line search before giving up (no step).
    pub line_search_tries: u32,
    /// Stop when the average reward has stopped improving (thesis 5.2.1).
    pub reward_convergence: Option<RewardConvergence>,
    /// Beyond the thesis: an entropy bonus added to every estimate.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub entropy: Option<EntropyBonus>,
    /// PPO's settings (present exactly when `method` is `ppo`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ppo: Option<PpoSettings>,
}

/// How PPO reuses one simulation: `epochs` passes over its rows, each cut
/// into `minibatches` contiguous shares of every rollout (one Adam step per
/// share), with the probability ratio clipped to [1 - clip, 1 + clip].
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PpoSettings {
    pub epochs: usize,
    pub minibatches: usize,
    pub clip: f64,
    /// Where the step size ends, moving linearly from `learning_rate` over
    /// the run's `max_updates` (absent: constant).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub final_learning_rate: Option<f64>,
    /// The first this many updates step up log P(the greedy oracle's moves)
    /// on the policy's own simulated states instead of the clipped
    /// surrogate (a warm start by imitation; 0 = none).
    #[serde(default, skip_serializing_if = "is_zero_updates")]
    pub imitation_updates: u64,
}

fn is_zero_updates(n: &u64) -> bool {
    *n == 0
}

impl Default for PpoSettings {
    fn default() -> Self {
        PpoSettings { epochs: 4, minibatches: 4, clip: 0.2, final_learning_rate: None, imitation_updates: 0 }
    }
}

impl PpoSettings {
    /// Adam steps per policy update.
    pub fn steps(&self) -> usize {
        self.epochs * self.minibatches
    }

    /// The step size at update `t` (0-based) of `max_updates`.
    pub fn learning_rate_at(&self, start: f64, t: u64, max_updates: u64) -> f64 {
        match self.final_learning_rate {
            None => start,
            Some(end) => start + (end - start) * (t as f64 / max_updates.max(1) as f64).min(1.0),
        }
    }
}

/// c_t * grad of the mean policy entropy over the estimate's observations is
/// added to each estimate, c_t = coefficient * (1 - t / anneal_updates)
/// falling to 0 (constant when `anneal_updates` is absent), so that the
/// policy explores early and still ends near-deterministic.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct EntropyBonus {
    pub coefficient: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub anneal_updates: Option<u64>,
    /// Where the annealed coefficient ends (default 0); a negative value
    /// turns the bonus into a penalty that sharpens the final policy.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub final_coefficient: f64,
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

impl EntropyBonus {
    /// The coefficient at policy update `t` (0-based).
    pub fn at(&self, t: u64) -> f64 {
        match self.anneal_updates {
            None => self.coefficient,
            Some(n) => {
                let progress = (t as f64 / n.max(1) as f64).min(1.0);
                if self.final_coefficient == 0.0 {
                    // Kept in this form so that existing runs stay bit-identical.
                    self.coefficient * (1.0 - progress)
                } else {
                    self.coefficient + (self.final_coefficient - self.coefficient) * progress
                }
            }
        }
    }
}

/// Thesis 5.2.1's third criterion, made precise: with m1 the mean of the
/// per-update average reward over the previous `window` updates and m2 over
/// the last `window`, stop once m2 - m1 < tolerance * |m1|.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct RewardConvergence {
    pub window: usize,
    pub tolerance: f64,
}

/// Why a run stopped.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum StopReason {
    GradientTolerance,
    MaxUpdates,
    RewardConverged,
    /// An update produced a non-finite number; the run keeps the parameters
    /// of the update before (kept last: checkpoints store the variant index).
    Diverged,
}

/// One point of a learning curve: what one policy update measured.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct CurvePoint {
    /// 1-based index of the policy update.
    pub update: u64,
    /// Average steps per episode in the simulation at the updated parameters
    /// (Adam: at the parameters before the step; OLPOMDP: over the segment,
    /// while they moved).
    pub mean_steps: f64,
    /// Average reward per agent-step in that simulation.
    pub mean_reward: f64,
    /// ||Delta||^2 of the gradient estimate of that simulation.
    pub gradient_norm_sq: f64,
    /// Time steps simulated by this run so far, every estimate counted.
    pub steps_during_learning: u64,
    /// Step taken along the search direction (0 when GSEARCH gave up).
    pub step_size: f64,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn entropy_schedule_moves_linearly_then_holds() {
        let fade = EntropyBonus { coefficient: 2.0, anneal_updates: Some(4), final_coefficient: 0.0 };
        let got: Vec<f64> = (0..6).map(|t| fade.at(t)).collect();
        assert_eq!(got, vec![2.0, 1.5, 1.0, 0.5, 0.0, 0.0]);
        let sharpen = EntropyBonus { final_coefficient: -1.0, ..fade };
        let got: Vec<f64> = (0..6).map(|t| sharpen.at(t)).collect();
        assert_eq!(got, vec![2.0, 1.25, 0.5, -0.25, -1.0, -1.0]);
        let constant = EntropyBonus { anneal_updates: None, ..fade };
        assert_eq!(constant.at(1_000), 2.0);
    }

    #[test]
    fn ppo_step_size_moves_linearly_to_its_end() {
        let fixed = PpoSettings::default();
        assert_eq!(fixed.learning_rate_at(0.004, 7, 10), 0.004);
        let fading = PpoSettings { final_learning_rate: Some(0.0), ..fixed };
        let got: Vec<f64> = [0, 5, 10, 20].iter().map(|&t| fading.learning_rate_at(0.004, t, 10)).collect();
        assert_eq!(got, vec![0.004, 0.002, 0.0, 0.0]);
    }

    /// `Diverged` came last, so the variant indices that older checkpoints
    /// store keep their meaning; it serialises as "diverged".
    #[test]
    fn diverged_is_the_last_stop_reason() {
        let reasons =
            [StopReason::GradientTolerance, StopReason::MaxUpdates, StopReason::RewardConverged, StopReason::Diverged];
        for (i, r) in reasons.iter().enumerate() {
            assert_eq!(postcard::to_allocvec(r).ok(), Some(vec![i as u8]));
        }
        assert_eq!(serde_json::to_string(&StopReason::Diverged).ok().as_deref(), Some("\"diverged\""));
    }
}
