//! A compiled experiment: everything a run needs that never changes while it
//! trains (world, sensor tables, network shape, GPOMDP settings).

use std::sync::Arc;

use serde::{Deserialize, Serialize};

use super::env::World;
use super::policy::Shape;
use super::sensor::Sensor;

/// How GPOMDP spends its T steps (thesis 5.1.1 and 5.1.2).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum EpisodeMode {
    /// Restart episodes until T steps are spent; z is reset at each episode end.
    Repeating,
    /// Stop at the first episode's end (or after T steps).
    NonRepeating,
}

/// Which average is subtracted from the discounted reward-to-go (5.1.3).
///
/// The thesis's eqs. 5.3/5.4 read literally subtract eta x (steps left in the
/// episode); with a negative eta that rewards longer episodes (SPEC). The
/// reading used here: eta_beta is the *discounted reward per step*, i.e. the
/// mean over the estimate's steps of the discounted reward-to-go J(t+1), and
/// it is subtracted once per step: Delta = 1/T sum_t score_t (J(t+1) - b).
/// A constant b leaves the estimate unbiased (E[score] = 0) and removes the
/// large common offset that J carries, which is what lowers the variance.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Baseline {
    None,
    /// b measured during the previous gradient estimate.
    Previous,
    /// b of the current estimate, subtracted after the fact (eq. 5.4's idea).
    Current,
    /// Low-pass filter (alpha 0.1) of the previous estimates' b.
    Filtered,
    /// Beyond the thesis: b depends on how many moves into its episode a
    /// step is, b_i = mean J over the estimate's steps with that index (all
    /// rollouts and agents). J's mean falls steeply through an episode (the
    /// terminal reward comes closer), so this removes far more variance than
    /// one constant. It includes the step's own J, a bias of order 1/(steps
    /// with that index) that vanishes with larger batches.
    PerStep,
    /// Beyond the thesis: `per_step`, with the means taken separately over
    /// the rollouts of each team size (`train_agents`). A lone robot's J at
    /// step i differs from an 8-robot team's by far more than either
    /// varies, so one pooled mean leaves that gap in every advantage. The
    /// same as `per_step` with one team size.
    PerStepPerTeam,
    /// Beyond the thesis, PPO only: b = V(x), a value network on the
    /// policy's observation fitted to the returns-to-go (`critic.rs`).
    Critic,
}

impl Baseline {
    /// Whether the baseline is taken from the estimate's own steps.
    pub fn is_after_the_fact(self) -> bool {
        matches!(self, Baseline::Current | Baseline::PerStep | Baseline::PerStepPerTeam | Baseline::Critic)
    }
}

/// Low-pass constant of the `filtered` baseline (thesis 5.1.3).
pub const BASELINE_FILTER_ALPHA: f64 = 0.1;

/// The `filtered` baseline after measuring `b`: `b` itself at first.
pub fn filter_baseline(filtered: Option<f64>, b: f64) -> f64 {
    filtered.map_or(b, |f| f + BASELINE_FILTER_ALPHA * (b - f))
}

#[derive(Clone, Debug)]
pub struct Problem {
    pub world: World,
    /// Shared by every problem of the same sensor ([`Experiment::shared_sensor`](super::spec::Experiment::shared_sensor)).
    pub sensor: Arc<Sensor>,
    pub shape: Shape,
    /// GPOMDP discount beta in [0, 1).
    pub beta: f64,
    /// T: time steps per gradient estimate.
    pub steps_per_estimate: usize,
    pub episodes: EpisodeMode,
    pub baseline: Baseline,
    /// Evaluation episodes stop (and count as capped) after this many steps.
    pub max_episode_steps: usize,
    /// Scale of the uniform initial weights U(-scale, scale).
    pub init_scale: f64,
}
