//! Imitation of the greedy oracle on recorded simulations (DAgger-style:
//! the states are the policy's own, the labels the oracle's), a warm start
//! for PPO (`optimizer.ppo.imitation_updates`).
//!
//! A row whose oracle moves are the action set M contributes
//! log sum_{u in M} mu_theta(u): the log-probability of moving toward the
//! target the oracle heads for, by either of the (one or two) shortest
//! moves. Its gradient through the logits is p_k [k in M] / P(M) - p_k.

use std::ops::Range;
use std::sync::atomic::AtomicBool;

use super::Record;
use crate::engine::policy::{MAX_HIDDEN, OUTPUTS, Policy, Shape};
use crate::engine::{Interrupted, STOP_CHECK_STEPS, check_stop};

/// log P(M) and its gradient through the logits, for probabilities `p` and
/// the action bit mask `mask` (0: no oracle move, the row is skipped).
fn log_probability_of_moves(p: &[f64; OUTPUTS], mask: u8) -> Option<(f64, [f64; OUTPUTS])> {
    if mask == 0 {
        return None;
    }
    let in_set = |k: usize| mask >> k & 1 == 1;
    let total: f64 = (0..OUTPUTS).filter(|&k| in_set(k)).map(|k| p[k]).sum();
    // The set's probability may round to 0 under a sharp wrong policy.
    let total = total.max(f64::MIN_POSITIVE);
    let mut dlogit = [0.0; OUTPUTS];
    for k in 0..OUTPUTS {
        dlogit[k] = if in_set(k) { p[k] / total } else { 0.0 } - p[k];
    }
    Some((total.ln(), dlogit))
}

impl Record {
    /// Records the greedy oracle's moves (for [`Record::imitation_gradient`])
    /// in the simulations from now on; off by default, as it costs a scan
    /// of the targets per agent-step.
    pub fn set_demonstrations(&mut self, on: bool) {
        self.demonstrate = on;
    }

    /// Writes into `grad` the sum over the rows in `range` of the gradient
    /// of log P(oracle moves) at `theta`. Needs a simulation recorded with
    /// demonstrations on.
    pub fn imitation_gradient(
        &mut self,
        shape: Shape,
        theta: &[f64],
        range: Range<usize>,
        grad: &mut [f64],
        stop: Option<&AtomicBool>,
    ) -> Result<(), Interrupted> {
        let ni = self.inputs;
        let net = self.take_policy(shape, theta);
        let mut hidden = [0.0; MAX_HIDDEN];
        let mut probs = [0.0; OUTPUTS];
        grad.fill(0.0);
        let mut result = Ok(());
        for k in range {
            if k % STOP_CHECK_STEPS == 0 && check_stop(stop).is_err() {
                result = Err(Interrupted);
                break;
            }
            let Some(&mask) = self.oracle_moves.get(k) else { break };
            let x = &self.xs[k * ni..(k + 1) * ni];
            net.forward(x, &mut hidden, &mut probs);
            if let Some((_, dlogit)) = log_probability_of_moves(&probs, mask) {
                shape.add_backprop(theta, x, &hidden, &dlogit, grad);
            }
        }
        self.policy = Some(net);
        result
    }

    /// The objective [`Record::imitation_gradient`] differentiates: the sum
    /// over `range` of log P(oracle moves) at `theta` (for checks against
    /// finite differences).
    pub fn imitation_value(&self, shape: Shape, theta: &[f64], range: Range<usize>) -> f64 {
        let net = Policy::new(shape, theta);
        let ni = self.inputs;
        let mut hidden = [0.0; MAX_HIDDEN];
        let mut probs = [0.0; OUTPUTS];
        range
            .filter_map(|k| {
                let mask = *self.oracle_moves.get(k)?;
                net.forward(&self.xs[k * ni..(k + 1) * ni], &mut hidden, &mut probs);
                log_probability_of_moves(&probs, mask).map(|(value, _)| value)
            })
            .sum()
    }

    /// Each row's oracle moves as an action bit mask (empty unless recorded
    /// with demonstrations on).
    pub fn oracle_moves(&self) -> &[u8] {
        &self.oracle_moves[..self.rows().min(self.oracle_moves.len())]
    }
}
