//! CONJPOMDP (thesis Algorithm 2, Polak-Ribiere) with GSEARCH (Algorithm 3).
//!
//! Every gradient evaluation is a fresh GPOMDP simulation. Every line search
//! starts at s0 (carrying the last step size over made most runs collapse
//! into saturated, looping policies); trial points are all measured from the
//! same start point theta0; after `line_search_tries` bracketing evaluations
//! without a bracket, no step is taken.

use super::{Abandon, Trainer, all_finite, dot, finite};
use crate::engine::train::{CurvePoint, StopReason};

impl Trainer<'_> {
    /// One CONJPOMDP iteration.
    pub(super) fn conjpomdp_update(&mut self) -> Result<Option<CurvePoint>, Abandon> {
        if self.state.gradient.is_empty() {
            self.state.gradient = vec![0.0; self.problem.shape.params()];
            let stats = self.grad(false, false)?;
            finite(stats.mean_reward)?;
            self.state.direction = self.state.gradient.clone();
        }
        let g_norm = dot(&self.state.gradient, &self.state.gradient);
        finite(g_norm)?;
        if g_norm < self.settings.gradient_tolerance {
            self.state.stopped = Some(StopReason::GradientTolerance);
            return Ok(None);
        }
        if self.state.updates >= self.settings.max_updates {
            self.state.stopped = Some(StopReason::MaxUpdates);
            return Ok(None);
        }
        let step = self.gsearch()?;
        for (th, h) in self.state.theta.iter_mut().zip(&self.state.direction) {
            *th += step * h;
        }
        all_finite(&self.state.theta)?;
        let stats = self.grad(false, true)?;
        finite(stats.mean_reward)?;
        // Polak-Ribiere: gamma = (Delta - g).Delta / ||g||^2, h = Delta + gamma h.
        let delta_norm = dot(&self.delta, &self.delta);
        finite(delta_norm)?;
        // ||g||^2 can underflow to 0 once the softmax saturates (scores near
        // 1e-303): gamma = 0/0 would turn h, and then theta, into NaN.
        let gamma = (delta_norm - dot(&self.state.gradient, &self.delta)) / g_norm;
        finite(gamma)?;
        for (h, d) in self.state.direction.iter_mut().zip(&self.delta) {
            *h = d + gamma * *h;
        }
        let along = dot(&self.state.direction, &self.delta);
        // Any non-finite entry of h makes this non-finite (inf * 0 is NaN).
        finite(along)?;
        if along < 0.0 {
            self.state.direction.copy_from_slice(&self.delta);
        }
        self.state.gradient.copy_from_slice(&self.delta);
        Ok(Some(self.finish_update(&stats, delta_norm, step)))
    }

    /// Delta . h at theta0 + s h, with Delta written to `self.delta`.
    fn projection_at(&mut self, step: f64) -> Result<f64, Abandon> {
        for ((t, th), h) in self.trial.iter_mut().zip(&self.state.theta).zip(&self.state.direction) {
            *t = th + step * h;
        }
        self.grad(true, true)?;
        // A non-finite projection would silently fail every comparison below
        // and end the search with no step.
        let p = dot(&self.delta, &self.state.direction);
        finite(p)?;
        Ok(p)
    }

    /// GSEARCH: returns the chosen step size, 0 if nothing was bracketed.
    fn gsearch(&mut self) -> Result<f64, Abandon> {
        let eps = self.settings.gradient_tolerance;
        let tries = self.settings.line_search_tries;
        let mut s = self.settings.initial_step;
        let mut p = self.projection_at(s)?;
        let (s_minus, p_minus, s_plus, p_plus);
        if p < 0.0 {
            // Step back to bracket the maximum.
            let (mut sp, mut pp) = (s, p);
            let mut bracketed = false;
            for _ in 0..tries {
                (sp, pp) = (s, p);
                s /= 2.0;
                p = self.projection_at(s)?;
                if p > -eps {
                    bracketed = true;
                    break;
                }
            }
            if !bracketed {
                return Ok(0.0);
            }
            (s_minus, p_minus, s_plus, p_plus) = (s, p, sp, pp);
        } else {
            // Step forward to bracket the maximum.
            let (mut sm, mut pm) = (s, p);
            let mut bracketed = false;
            for _ in 0..tries {
                (sm, pm) = (s, p);
                s *= 2.0;
                p = self.projection_at(s)?;
                if p < eps {
                    bracketed = true;
                    break;
                }
            }
            if !bracketed {
                return Ok(0.0);
            }
            (s_minus, p_minus, s_plus, p_plus) = (sm, pm, s, p);
        }
        let step = if p_minus > 0.0 && p_plus < 0.0 {
            (s_minus * p_plus - s_plus * p_minus) / (p_plus - p_minus)
        } else {
            (s_minus + s_plus) / 2.0
        };
        finite(step)?;
        Ok(step)
    }
}
