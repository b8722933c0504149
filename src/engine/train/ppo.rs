//! PPO (Schulman et al. 2017): one batch of simulations at theta, then
//! `epochs` passes over its rows, each cut into `minibatches` shares, one
//! Adam step on the clipped surrogate per share. Advantages are J(t+1) - b
//! with the spec's baseline, normalised over the batch. The sample reuse is
//! the point: many policy steps per simulated step.

use super::{Abandon, Trainer, all_finite, dot, finite};
use crate::engine::train::{CurvePoint, StopReason};

/// Adam's constants, as in [`super::adam`].
const BETA1: f64 = 0.9;
const BETA2: f64 = 0.999;
const EPS: f64 = 1e-8;

impl Trainer<'_> {
    /// One PPO update. The curve point reports the simulation (at theta
    /// before the update) and the first minibatch's ||gradient||^2 (taken
    /// there, where the surrogate's gradient is the policy gradient's); the
    /// run stops when that is below `gradient_tolerance`.
    pub(super) fn ppo_update(&mut self) -> Result<Option<CurvePoint>, Abandon> {
        if self.state.updates >= self.settings.max_updates {
            self.state.stopped = Some(StopReason::MaxUpdates);
            return Ok(None);
        }
        let ppo = self.settings.ppo.unwrap_or_default();
        let k = self.problem.shape.params();
        if self.state.moments.len() != 2 * k {
            self.state.moments = vec![0.0; 2 * k];
        }
        let tracked = self.tracked_baseline();
        let entropy = self.entropy_now();
        let rollouts = self.settings.rollouts.max(self.training.teams());
        let seeds: Vec<u64> = (0..rollouts).map(|_| self.state.rng.next_u64()).collect();
        let stats =
            self.batch.simulate(self.problem, self.training, &self.state.theta, &seeds, self.threads, self.stop)?;
        self.note_estimate(stats.mean_return_to_go, stats.steps);
        finite(stats.mean_reward)?;
        self.batch.set_normalised_advantages(self.problem.baseline, tracked, &stats);
        let lr = ppo.learning_rate_at(self.settings.learning_rate, self.state.updates, self.settings.max_updates);
        let steps = ppo.steps() as u64;
        let mut first_norm = None;
        for i in 0..steps {
            let part = (i as usize % ppo.minibatches, ppo.minibatches);
            let shape = self.problem.shape;
            let theta = &self.state.theta;
            let rows = self.batch.surrogate(
                shape,
                theta,
                ppo.clip,
                entropy,
                part,
                self.threads,
                &mut self.delta,
                self.stop,
            )?;
            if rows == 0 {
                // Short records (non-repeating episodes) left this share empty.
                continue;
            }
            let norm = dot(&self.delta, &self.delta);
            finite(norm)?;
            if first_norm.is_none() {
                first_norm = Some(norm);
                // As Adam's: the estimate at theta_old is below the tolerance.
                if norm < self.settings.gradient_tolerance {
                    self.state.stopped = Some(StopReason::GradientTolerance);
                    return Ok(None);
                }
            }
            // Bias corrections reach 1 long before the exponent would overflow.
            let t = (self.state.updates * steps + i + 1).min(1_000_000) as i32;
            let (c1, c2) = (1.0 - BETA1.powi(t), 1.0 - BETA2.powi(t));
            let (m, v) = self.state.moments.split_at_mut(k);
            for (((th, g), m), v) in self.state.theta.iter_mut().zip(&self.delta).zip(m).zip(v) {
                *m = BETA1 * *m + (1.0 - BETA1) * g;
                *v = BETA2 * *v + (1.0 - BETA2) * g * g;
                *th += lr * (*m / c1) / ((*v / c2).sqrt() + EPS);
            }
            all_finite(&self.state.theta)?;
        }
        all_finite(&self.state.moments)?;
        Ok(Some(self.finish_update(&stats, first_norm.unwrap_or(0.0), lr)))
    }
}
