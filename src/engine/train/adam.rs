//! Adam (Kingma & Ba) ascent on GPOMDP estimates: one fresh estimate per
//! policy update, no line search; the moments live in the checkpoint.

use super::{Abandon, Trainer, all_finite, dot, finite};
use crate::engine::train::{CurvePoint, StopReason};

const BETA1: f64 = 0.9;
const BETA2: f64 = 0.999;
const EPS: f64 = 1e-8;

/// One Adam step at step count `t` (1-based): updates the first then
/// second moments (`moments`, 2 x params long) with `g` and moves
/// `params += step m_hat / (sqrt(v_hat) + eps)`; a negative `step`
/// descends.
pub(super) fn adam_step(params: &mut [f64], moments: &mut [f64], g: &[f64], step: f64, t: i32) {
    let (c1, c2) = (1.0 - BETA1.powi(t), 1.0 - BETA2.powi(t));
    let (m, v) = moments.split_at_mut(params.len());
    for (((p, g), m), v) in params.iter_mut().zip(g).zip(m).zip(v) {
        *m = BETA1 * *m + (1.0 - BETA1) * g;
        *v = BETA2 * *v + (1.0 - BETA2) * g * g;
        *p += step * (*m / c1) / ((*v / c2).sqrt() + EPS);
    }
}

impl Trainer<'_> {
    /// Adam ascent: one fresh estimate at theta, then
    /// theta += lr m_hat / (sqrt(v_hat) + eps). The curve point reports that
    /// estimate's simulation (at theta before the step).
    pub(super) fn adam_update(&mut self) -> Result<Option<CurvePoint>, Abandon> {
        if self.state.updates >= self.settings.max_updates {
            self.state.stopped = Some(StopReason::MaxUpdates);
            return Ok(None);
        }
        let k = self.problem.shape.params();
        if self.state.moments.len() != 2 * k {
            self.state.moments = vec![0.0; 2 * k];
        }
        let stats = self.grad(false, true)?;
        let delta_norm = dot(&self.delta, &self.delta);
        finite(delta_norm)?;
        finite(stats.mean_reward)?;
        if delta_norm < self.settings.gradient_tolerance {
            self.state.stopped = Some(StopReason::GradientTolerance);
            return Ok(None);
        }
        let lr = self.settings.learning_rate;
        adam_step(&mut self.state.theta, &mut self.state.moments, &self.delta, lr, (self.state.updates + 1) as i32);
        all_finite(&self.state.theta)?;
        all_finite(&self.state.moments)?;
        Ok(Some(self.finish_update(&stats, delta_norm, lr)))
    }
}
