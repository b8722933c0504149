//! Adam (Kingma & Ba) ascent on GPOMDP estimates: one fresh estimate per
//! policy update, no line search; the moments live in the checkpoint.

use super::{Abandon, Trainer, all_finite, dot, finite};
use crate::engine::train::{CurvePoint, StopReason};

impl Trainer<'_> {
    /// Adam ascent: one fresh estimate at theta, then
    /// theta += lr m_hat / (sqrt(v_hat) + eps). The curve point reports that
    /// estimate's simulation (at theta before the step).
    pub(super) fn adam_update(&mut self) -> Result<Option<CurvePoint>, Abandon> {
        const BETA1: f64 = 0.9;
        const BETA2: f64 = 0.999;
        const EPS: f64 = 1e-8;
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
        let t = (self.state.updates + 1) as i32;
        let (c1, c2) = (1.0 - BETA1.powi(t), 1.0 - BETA2.powi(t));
        let lr = self.settings.learning_rate;
        let (m, v) = self.state.moments.split_at_mut(k);
        for (((th, g), m), v) in self.state.theta.iter_mut().zip(&self.delta).zip(m).zip(v) {
            *m = BETA1 * *m + (1.0 - BETA1) * g;
            *v = BETA2 * *v + (1.0 - BETA2) * g * g;
            *th += lr * (*m / c1) / ((*v / c2).sqrt() + EPS);
        }
        all_finite(&self.state.theta)?;
        all_finite(&self.state.moments)?;
        Ok(Some(self.finish_update(&stats, delta_norm, lr)))
    }
}
