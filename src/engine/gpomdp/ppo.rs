//! PPO's clipped surrogate (Schulman et al. 2017) on a recorded simulation,
//! so that one simulation can feed several policy steps.
//!
//! A row (agent-step) recorded under theta_old, with action u and advantage
//! A, contributes min(rho A, clip(rho, 1 - eps, 1 + eps) A), rho =
//! mu_theta(u) / mu_old(u). Its gradient is rho A d log mu_theta(u), or 0
//! where the clipped term is the smaller (rho past 1 + eps with A > 0, or
//! below 1 - eps with A < 0): a row stops pulling once the policy has moved
//! far enough its way. At theta = theta_old every rho is 1 and the gradient
//! is the fast-form GPOMDP estimate with advantages as weights.

use std::ops::Range;
use std::sync::atomic::AtomicBool;

use super::{Offset, Record, Taken, weighted_score_sum};
use crate::engine::critic::CriticShape;
use crate::engine::policy::{OUTPUTS, Policy, Shape};
use crate::engine::{Interrupted, STOP_CHECK_STEPS, check_stop};

/// Per-record scratch of the surrogate, reused between updates.
#[derive(Clone, Debug, Default)]
pub(super) struct Scratch {
    advantages: Vec<f64>,
    hs: Vec<f64>,
    ps: Vec<[f64; OUTPUTS]>,
}

impl Record {
    /// Sets every row's advantage to J(t+1) - b and returns their sum and
    /// sum of squares (a pooled normalisation in one pass: cancellation in
    /// E[A^2] - E[A]^2 costs about 1e-16 mean^2 / variance of relative
    /// precision, negligible for returns minus a baseline).
    pub fn set_advantages(&mut self, baseline: Offset) -> (f64, f64) {
        let rows = self.rows();
        let agents = self.agents;
        let advantages = &mut self.surrogate.advantages;
        advantages.clear();
        advantages.extend((0..rows).map(|k| self.returns[k] - baseline.at(self.episode_step[k / agents])));
        let sum = advantages.iter().sum();
        let squares = advantages.iter().map(|a| a * a).sum();
        (sum, squares)
    }

    /// Sets every row's advantage to J(t+1) - V(x) under the critic `phi`
    /// and returns their sum and sum of squares, as [`Record::set_advantages`].
    pub fn set_critic_advantages(
        &mut self,
        shape: CriticShape,
        phi: &[f64],
        stop: Option<&AtomicBool>,
    ) -> Result<(f64, f64), Interrupted> {
        let (rows, ni) = (self.rows(), self.inputs);
        let mut hidden = vec![0.0; shape.hidden];
        let advantages = &mut self.surrogate.advantages;
        advantages.clear();
        for k in 0..rows {
            if k % STOP_CHECK_STEPS == 0 {
                check_stop(stop)?;
            }
            let v = shape.value(phi, &self.xs[k * ni..(k + 1) * ni], &mut hidden);
            advantages.push(self.returns[k] - v);
        }
        let sum = advantages.iter().sum();
        let squares = advantages.iter().map(|a| a * a).sum();
        Ok((sum, squares))
    }

    /// Writes into `grad` the sum over the rows in `range` of the gradient
    /// of (V(x) - J(t+1))^2 / 2 at the critic `phi`.
    pub fn critic_gradient(
        &self,
        shape: CriticShape,
        phi: &[f64],
        range: Range<usize>,
        grad: &mut [f64],
        stop: Option<&AtomicBool>,
    ) -> Result<(), Interrupted> {
        let ni = self.inputs;
        let mut hidden = vec![0.0; shape.hidden];
        grad.fill(0.0);
        for k in range {
            if k % STOP_CHECK_STEPS == 0 {
                check_stop(stop)?;
            }
            let x = &self.xs[k * ni..(k + 1) * ni];
            shape.add_squared_error_gradient(phi, x, self.returns[k], &mut hidden, grad);
        }
        Ok(())
    }

    /// A <- (A - mean) * scale on every row.
    pub fn normalise_advantages(&mut self, mean: f64, scale: f64) {
        self.surrogate.advantages.iter_mut().for_each(|a| *a = (*a - mean) * scale);
    }

    /// Writes into `grad` the sum over the rows in `range` of the clipped
    /// surrogate's gradient at `theta`, plus `entropy` times that of each
    /// row's policy entropy there (unscaled sums, like the fast form's).
    #[allow(clippy::too_many_arguments)] // the rows, the network and the flag
    pub fn surrogate_gradient(
        &mut self,
        shape: Shape,
        theta: &[f64],
        range: Range<usize>,
        clip: f64,
        entropy: f64,
        grad: &mut [f64],
        stop: Option<&AtomicBool>,
    ) -> Result<(), Interrupted> {
        let (ni, nh) = (self.inputs, self.hidden);
        let rows = self.rows();
        let net = self.take_policy(shape, theta);
        let scratch = &mut self.surrogate;
        scratch.hs.resize(rows * nh, 0.0);
        scratch.ps.resize(rows, [0.0; OUTPUTS]);
        for k in range.clone() {
            if k % STOP_CHECK_STEPS == 0 && check_stop(stop).is_err() {
                self.policy = Some(net);
                return Err(Interrupted);
            }
            net.forward(&self.xs[k * ni..(k + 1) * ni], &mut scratch.hs[k * nh..(k + 1) * nh], &mut scratch.ps[k]);
        }
        self.policy = Some(net);
        let (old, now, actions, advantages) = (&self.ps, &scratch.ps, &self.actions, &scratch.advantages);
        let weight_of = |k: usize| {
            let u = usize::from(actions[k]);
            // The action was drawn from old, so its probability is above 0 but
            // may round to it.
            let rho = now[k][u] / old[k][u].max(f64::MIN_POSITIVE);
            let a = advantages[k];
            let clipped = (a > 0.0 && rho > 1.0 + clip) || (a < 0.0 && rho < 1.0 - clip);
            if clipped { 0.0 } else { rho * a }
        };
        let taken = Taken { xs: &self.xs, hs: &scratch.hs, ps: &scratch.ps, actions: &self.actions };
        let buffers = (&mut self.dlogits, &mut self.dhs);
        weighted_score_sum(shape, theta, &taken, range, weight_of, entropy, buffers, grad, stop)
    }
}

impl Record {
    /// The objective whose gradient [`Record::surrogate_gradient`] takes:
    /// the sum over `range` of min(rho A, clip(rho, 1 - clip, 1 + clip) A)
    /// plus `entropy` times each row's policy entropy, at `theta` (for
    /// checks against finite differences).
    pub fn surrogate_value(&self, shape: Shape, theta: &[f64], range: Range<usize>, clip: f64, entropy: f64) -> f64 {
        let net = Policy::new(shape, theta);
        let (ni, nh) = (self.inputs, self.hidden);
        let mut hidden = vec![0.0; nh];
        let mut probs = [0.0; OUTPUTS];
        range
            .map(|k| {
                net.forward(&self.xs[k * ni..(k + 1) * ni], &mut hidden, &mut probs);
                let u = usize::from(self.actions[k]);
                let rho = probs[u] / self.ps[k][u];
                let a = self.surrogate.advantages[k];
                (rho * a).min(rho.clamp(1.0 - clip, 1.0 + clip) * a) + entropy * super::entropy(&probs)
            })
            .sum()
    }
}
