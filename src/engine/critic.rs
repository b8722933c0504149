//! Beyond the thesis: a learned value baseline for PPO (`"baseline":
//! "critic"`). V(x) = w2 . tanh(W1 x + b1) + b2 reads the policy's own
//! observation and is fitted by least squares to each batch's discounted
//! returns-to-go J(t+1); the advantages are then J(t+1) - V(x_t). A baseline
//! that depends on the observation only leaves the policy gradient unbiased
//! (the score's mean over actions is zero) and takes out what the per-step
//! mean leaves in: how much is still to search and how far it lies.
//!
//! phi layout: W1 [H x I] row-major, b1 [H], w2 [H], b2.

use super::fastmath;
use super::rng::Rng;

/// Sizes of the value network (the policy's inputs and hidden count).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CriticShape {
    pub inputs: usize,
    pub hidden: usize,
}

impl CriticShape {
    pub fn params(&self) -> usize {
        self.hidden * self.inputs + 2 * self.hidden + 1
    }

    /// W1 and b1 uniform in (-scale, scale); w2 and b2 zero, so V starts at 0
    /// and the first advantages are the plain returns.
    pub fn init(&self, scale: f64, rng: &mut Rng) -> Vec<f64> {
        let first = self.hidden * self.inputs + self.hidden;
        let mut phi: Vec<f64> = (0..first).map(|_| rng.uniform_in(-scale, scale)).collect();
        phi.resize(self.params(), 0.0);
        phi
    }

    /// V(x), with the hidden activations left in `hidden`.
    pub fn value(&self, phi: &[f64], x: &[f64], hidden: &mut [f64]) -> f64 {
        let (h, i) = (self.hidden, self.inputs);
        let (w1, rest) = phi.split_at(h * i);
        let (b1, rest) = rest.split_at(h);
        let (w2, b2) = rest.split_at(h);
        for (j, hj) in hidden[..h].iter_mut().enumerate() {
            *hj = fastmath::tanh(b1[j] + fastmath::dot(&w1[j * i..(j + 1) * i], x));
        }
        b2[0] + fastmath::dot(w2, &hidden[..h])
    }

    /// Adds d/dphi of (V(x) - target)^2 / 2 to `grad`; returns V(x).
    pub fn add_squared_error_gradient(
        &self,
        phi: &[f64],
        x: &[f64],
        target: f64,
        hidden: &mut [f64],
        grad: &mut [f64],
    ) -> f64 {
        let v = self.value(phi, x, hidden);
        let e = v - target;
        let (h, i) = (self.hidden, self.inputs);
        let w2 = &phi[h * i + h..h * i + 2 * h];
        let (g_w1, rest) = grad.split_at_mut(h * i);
        let (g_b1, rest) = rest.split_at_mut(h);
        let (g_w2, g_b2) = rest.split_at_mut(h);
        g_b2[0] += e;
        for j in 0..h {
            let hj = hidden[j];
            g_w2[j] += e * hj;
            let dj = e * w2[j] * (1.0 - hj * hj);
            g_b1[j] += dj;
            for (g, xi) in g_w1[j * i..(j + 1) * i].iter_mut().zip(x) {
                *g += dj * xi;
            }
        }
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The gradient of the squared error against central differences, at a
    /// point where every layer carries weight.
    #[test]
    fn squared_error_gradient_matches_finite_differences() {
        let shape = CriticShape { inputs: 5, hidden: 3 };
        let mut rng = Rng::new(9, 0);
        let phi: Vec<f64> = (0..shape.params()).map(|_| rng.uniform_in(-1.0, 1.0)).collect();
        let x = [0.3, -0.7, 0.1, 0.9, -0.2];
        let target = 0.4;
        let mut hidden = vec![0.0; shape.hidden];
        let loss = |p: &[f64], hidden: &mut [f64]| (shape.value(p, &x, hidden) - target).powi(2) / 2.0;
        let mut grad = vec![0.0; shape.params()];
        shape.add_squared_error_gradient(&phi, &x, target, &mut hidden, &mut grad);
        for k in 0..shape.params() {
            let (mut up, mut down) = (phi.clone(), phi.clone());
            up[k] += 1e-6;
            down[k] -= 1e-6;
            let fd = (loss(&up, &mut hidden) - loss(&down, &mut hidden)) / 2e-6;
            assert!((fd - grad[k]).abs() < 1e-7, "parameter {k}: {fd} by differences, {} by hand", grad[k]);
        }
    }

    /// A fresh critic reads 0 everywhere.
    #[test]
    fn a_fresh_critic_reads_zero() {
        let shape = CriticShape { inputs: 4, hidden: 6 };
        let phi = shape.init(0.5, &mut Rng::new(1, 0));
        assert_eq!(phi.len(), shape.params());
        assert_eq!(shape.value(&phi, &[1.0, -1.0, 0.5, 0.0], &mut [0.0; 6]), 0.0);
    }
}
