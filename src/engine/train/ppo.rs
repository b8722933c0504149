//! PPO (Schulman et al. 2017): one batch of simulations at theta, then
//! `epochs` passes over its rows, each cut into `minibatches` shares, one
//! Adam step on the clipped surrogate per share. Advantages are J(t+1) - b
//! with the spec's baseline, normalised over the batch. The sample reuse is
//! the point: many policy steps per simulated step. The first
//! `imitation_updates` take the same Adam steps up log P(the greedy
//! oracle's moves) on the batch's states instead (a warm start).

use super::adam::adam_step;
use super::{Abandon, Trainer, all_finite, dot, finite};
use crate::engine::critic::CriticShape;
use crate::engine::problem::Baseline;
use crate::engine::train::{CurvePoint, StopReason};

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
        let critic = (self.problem.baseline == Baseline::Critic)
            .then_some(CriticShape { inputs: self.problem.shape.inputs, hidden: self.problem.shape.hidden });
        if let Some(c) = critic.filter(|c| self.state.critic.len() != c.params()) {
            // Drawn only by critic runs, so every other run keeps its stream.
            self.state.critic = c.init(self.problem.init_scale, &mut self.state.rng);
            self.state.critic_moments = vec![0.0; 2 * c.params()];
        }
        let tracked = self.tracked_baseline();
        let entropy = self.entropy_now();
        let imitating = self.state.updates < ppo.imitation_updates;
        self.batch.set_demonstrations(imitating);
        let rollouts = self.settings.rollouts.max(self.training.teams());
        let seeds: Vec<u64> = (0..rollouts).map(|_| self.state.rng.next_u64()).collect();
        let stats =
            self.batch.simulate(self.problem, self.training, &self.state.theta, &seeds, self.threads, self.stop)?;
        self.note_estimate(stats.mean_return_to_go, stats.steps);
        finite(stats.mean_reward)?;
        match critic {
            _ if imitating => {}
            // Advantages from the critic as it stood before this batch, which
            // it is fitted to only afterwards.
            Some(c) => self.batch.set_normalised_critic_advantages(c, &self.state.critic, self.threads, self.stop)?,
            None => self.batch.set_normalised_advantages(self.problem.baseline, tracked, &stats),
        }
        let lr = ppo.learning_rate_at(self.settings.learning_rate, self.state.updates, self.settings.max_updates);
        let steps = ppo.steps() as u64;
        let mut first_norm = None;
        for i in 0..steps {
            let part = (i as usize % ppo.minibatches, ppo.minibatches);
            let shape = self.problem.shape;
            let theta = &self.state.theta;
            let rows = if imitating {
                self.batch.imitation_gradient(shape, theta, part, self.threads, &mut self.delta, self.stop)?
            } else {
                self.batch.surrogate(shape, theta, ppo.clip, entropy, part, self.threads, &mut self.delta, self.stop)?
            };
            if rows == 0 {
                // Short records (non-repeating episodes) left this share empty.
                continue;
            }
            let norm = dot(&self.delta, &self.delta);
            finite(norm)?;
            if first_norm.is_none() {
                first_norm = Some(norm);
                // As Adam's: the estimate at theta_old is below the tolerance
                // (a policy gradient's, so not while imitating).
                if norm < self.settings.gradient_tolerance && !imitating {
                    self.state.stopped = Some(StopReason::GradientTolerance);
                    return Ok(None);
                }
            }
            // Bias corrections reach 1 long before the exponent would overflow.
            let t = (self.state.updates * steps + i + 1).min(1_000_000) as i32;
            adam_step(&mut self.state.theta, &mut self.state.moments, &self.delta, lr, t);
            all_finite(&self.state.theta)?;
        }
        all_finite(&self.state.moments)?;
        if let Some(c) = critic {
            self.fit_critic(c, lr, steps)?;
        }
        Ok(Some(self.finish_update(&stats, first_norm.unwrap_or(0.0), lr)))
    }

    /// The critic's share of a PPO update: over the same minibatches, one
    /// Adam step down the mean squared error (V(x) - J(t+1))^2 / 2 each.
    fn fit_critic(&mut self, c: CriticShape, lr: f64, steps: u64) -> Result<(), Abandon> {
        let ppo = self.settings.ppo.unwrap_or_default();
        let k = c.params();
        let mut g = vec![0.0; k];
        for i in 0..steps {
            let part = (i as usize % ppo.minibatches, ppo.minibatches);
            if self.batch.critic_gradient(c, &self.state.critic, part, self.threads, &mut g, self.stop)? == 0 {
                continue;
            }
            finite(dot(&g, &g))?;
            let t = (self.state.updates * steps + i + 1).min(1_000_000) as i32;
            adam_step(&mut self.state.critic, &mut self.state.critic_moments, &g, -lr, t);
        }
        all_finite(&self.state.critic)?;
        all_finite(&self.state.critic_moments)
    }
}
