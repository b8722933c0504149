//! The policy network of thesis 4.4: inputs -> H tanh nodes -> 4 exp outputs,
//! mu(u) = y_u / sum_k y_k (a softmax, computed stably by subtracting the
//! largest logit). All agents share one parameter vector theta.
//!
//! theta layout (row-major): W1 [H x I], b1 [H], W2 [4 x H], b2 [4].

use serde::{Deserialize, Serialize};

use super::fastmath;
use super::rng::Rng;

pub const OUTPUTS: usize = 4;
/// Largest hidden layer the spec allows (scratch buffers are sized by it).
pub const MAX_HIDDEN: usize = 512;

/// Sizes of the network; theta's length follows from them.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Shape {
    pub inputs: usize,
    pub hidden: usize,
}

impl Shape {
    pub fn params(&self) -> usize {
        self.hidden * self.inputs + self.hidden + OUTPUTS * self.hidden + OUTPUTS
    }
    pub fn w1(&self) -> std::ops::Range<usize> {
        0..self.hidden * self.inputs
    }
    pub fn b1(&self) -> std::ops::Range<usize> {
        let s = self.hidden * self.inputs;
        s..s + self.hidden
    }
    pub fn w2(&self) -> std::ops::Range<usize> {
        let s = self.hidden * self.inputs + self.hidden;
        s..s + OUTPUTS * self.hidden
    }
    pub fn b2(&self) -> std::ops::Range<usize> {
        let s = self.hidden * self.inputs + self.hidden + OUTPUTS * self.hidden;
        s..s + OUTPUTS
    }

    /// Initial parameters: every entry uniform in (-scale, scale).
    pub fn init(&self, scale: f64, rng: &mut Rng) -> Vec<f64> {
        (0..self.params()).map(|_| rng.uniform_in(-scale, scale)).collect()
    }

    /// Adds `weight * grad log mu_action(theta, x)` to `grad` (eqs. 4.10 and
    /// 4.11), given the forward pass's `hidden` and `probs`.
    #[inline]
    #[allow(clippy::too_many_arguments)] // the forward pass's pieces, kept apart to avoid copies
    pub fn add_score(
        &self,
        theta: &[f64],
        x: &[f64],
        hidden: &[f64],
        probs: &[f64; OUTPUTS],
        action: usize,
        weight: f64,
        grad: &mut [f64],
    ) {
        // Output layer: d log mu_u / d logit_k = [k == u] - p_k (eq. 4.10).
        let mut dlogit = [0.0; OUTPUTS];
        for k in 0..OUTPUTS {
            dlogit[k] = weight * (f64::from(u8::from(k == action)) - probs[k]);
        }
        self.add_backprop(theta, x, hidden, &dlogit, grad);
    }

    /// Adds the parameter gradient of any function of the logits whose
    /// gradient is `dlogit`, through the network at input `x`.
    #[inline]
    pub fn add_backprop(&self, theta: &[f64], x: &[f64], hidden: &[f64], dlogit: &[f64; OUTPUTS], grad: &mut [f64]) {
        let (h, inputs) = (self.hidden, self.inputs);
        let hidden = &hidden[..h];
        let w2 = &theta[self.w2()];
        let (g_w1, rest) = grad.split_at_mut(h * inputs);
        let (g_b1, rest) = rest.split_at_mut(h);
        let (g_w2, g_b2) = rest.split_at_mut(OUTPUTS * h);
        // Hidden layer (eq. 4.11): dh_j = sum_k ([k == u] - p_k) W2[k,j] (1 - h_j^2);
        // summed output by output so that every loop is a vectorisable axpy.
        let mut dh_buf = [0.0f64; MAX_HIDDEN];
        let dh = &mut dh_buf[..h];
        for k in 0..OUTPUTS {
            let d = dlogit[k];
            let w2_row = &w2[k * h..(k + 1) * h];
            for (b, w) in dh.iter_mut().zip(w2_row) {
                *b += d * w;
            }
            for (g, hj) in g_w2[k * h..(k + 1) * h].iter_mut().zip(hidden) {
                *g += d * hj;
            }
            g_b2[k] += d;
        }
        for ((b, g), hj) in dh.iter_mut().zip(g_b1.iter_mut()).zip(hidden) {
            *b *= 1.0 - hj * hj;
            *g += *b;
        }
        for (j, &dj) in dh.iter().enumerate() {
            for (g, xi) in g_w1[j * inputs..(j + 1) * inputs].iter_mut().zip(x) {
                *g += dj * xi;
            }
        }
    }
}

/// A network ready to run: the parameters plus a column-major copy of W1,
/// so that the hidden layer is computed as I vectorised axpy passes of length
/// H (no horizontal sums). Rebuild with [`Policy::set_theta`] when theta moves.
#[derive(Clone, Debug)]
pub struct Policy {
    shape: Shape,
    theta: Vec<f64>,
    /// W1 transposed: `w1t[i * H + j] = W1[j, i]`.
    w1t: Vec<f64>,
    /// W2 transposed: `w2t[j][k] = W2[k, j]`, so the four logits are one
    /// vector updated node by node.
    w2t: Vec<[f64; OUTPUTS]>,
}

impl Policy {
    pub fn new(shape: Shape, theta: &[f64]) -> Policy {
        let w2t = vec![[0.0; OUTPUTS]; shape.hidden];
        let mut p = Policy { shape, theta: Vec::new(), w1t: vec![0.0; shape.hidden * shape.inputs], w2t };
        p.set_theta(theta);
        p
    }

    pub fn set_theta(&mut self, theta: &[f64]) {
        debug_assert_eq!(theta.len(), self.shape.params());
        self.theta.clear();
        self.theta.extend_from_slice(theta);
        let (h, i) = (self.shape.hidden, self.shape.inputs);
        let w1 = &theta[self.shape.w1()];
        for j in 0..h {
            for k in 0..i {
                self.w1t[k * h + j] = w1[j * i + k];
            }
        }
        let w2 = &theta[self.shape.w2()];
        for (j, col) in self.w2t.iter_mut().enumerate() {
            for (k, w) in col.iter_mut().enumerate() {
                *w = w2[k * h + j];
            }
        }
    }

    pub fn shape(&self) -> Shape {
        self.shape
    }
    pub fn theta(&self) -> &[f64] {
        &self.theta
    }

    /// Forward pass: hidden activations into `hidden`, action probabilities
    /// into `probs`.
    #[inline]
    pub fn forward(&self, x: &[f64], hidden: &mut [f64], probs: &mut [f64; OUTPUTS]) {
        let s = &self.shape;
        debug_assert_eq!(x.len(), s.inputs);
        let hidden = &mut hidden[..s.hidden];
        let b1 = &self.theta[s.b1()];
        // The hidden layer in register blocks of lanes: each block's sums stay
        // in registers over all inputs (one pass of loads, no stores between
        // inputs). Every sum is b1 then the inputs in order, as one axpy pass
        // per input would give, so the blocking does not change a bit.
        let mut j0 = 0;
        while j0 < s.hidden {
            j0 += match s.hidden - j0 {
                rest if rest >= 32 => hidden_block::<32>(&self.w1t, b1, x, j0, hidden),
                rest if rest >= 16 => hidden_block::<16>(&self.w1t, b1, x, j0, hidden),
                rest if rest >= 8 => hidden_block::<8>(&self.w1t, b1, x, j0, hidden),
                rest if rest >= 4 => hidden_block::<4>(&self.w1t, b1, x, j0, hidden),
                _ => hidden_block::<1>(&self.w1t, b1, x, j0, hidden),
            };
        }
        // A separate pass so that the tanh kernel vectorises across nodes.
        for hj in hidden.iter_mut() {
            *hj = fastmath::tanh(*hj);
        }
        let logits = logits(&self.w2t, hidden, &self.theta[s.b2()]);
        softmax(&logits, probs);
    }

    /// Adds `weight * grad log mu_action(theta, x)` to `grad`.
    #[inline]
    pub fn add_score(
        &self,
        x: &[f64],
        hidden: &[f64],
        probs: &[f64; OUTPUTS],
        action: usize,
        weight: f64,
        grad: &mut [f64],
    ) {
        self.shape.add_score(&self.theta, x, hidden, probs, action, weight, grad);
    }
}

/// Hidden sums of nodes `j0..j0 + L` (returns L): b1 plus each nonzero
/// input times its column of W1 (`w1t` column-major, H rows per input).
// Never inlined: compiled on its own, the block gets the same registers and
// vector code in every binary.
#[inline(never)]
fn hidden_block<const L: usize>(w1t: &[f64], b1: &[f64], x: &[f64], j0: usize, hidden: &mut [f64]) -> usize {
    let h = b1.len();
    let mut acc = [0.0f64; L];
    acc.copy_from_slice(&b1[j0..j0 + L]);
    for (i, &xi) in x.iter().enumerate() {
        // Features outside the grid are exactly 0: nothing to add.
        if xi == 0.0 {
            continue;
        }
        // A fixed-size array, so the block vectorises whatever the caller.
        let Some(col) = w1t[i * h + j0..].first_chunk::<L>() else { unreachable!("the block lies inside W1") };
        for l in 0..L {
            acc[l] = xi.mul_add(col[l], acc[l]);
        }
    }
    hidden[j0..j0 + L].copy_from_slice(&acc);
    L
}

/// logit_k = W2[k, :] . hidden + b2[k], each dot product summed as
/// [`fastmath::dot`] sums it (four partial sums over the nodes j = m mod 4,
/// combined as (s0 + s1) + (s2 + s3), then the tail beyond the last full
/// four), so the result equals `dot(W2[k, :], hidden) + b2[k]` bit for bit;
/// the four outputs share each node's load and broadcast.
#[inline(never)]
fn logits(w2t: &[[f64; OUTPUTS]], hidden: &[f64], b2: &[f64]) -> [f64; OUTPUTS] {
    let n = hidden.len().min(w2t.len());
    let chunks = n / 4;
    let mut acc = [[0.0f64; OUTPUTS]; 4];
    for c in 0..chunks {
        for (m, acc_m) in acc.iter_mut().enumerate() {
            let j = 4 * c + m;
            let hj = hidden[j];
            for (s, w) in acc_m.iter_mut().zip(&w2t[j]) {
                *s = hj.mul_add(*w, *s);
            }
        }
    }
    let mut tail = [0.0f64; OUTPUTS];
    for j in 4 * chunks..n {
        for (s, w) in tail.iter_mut().zip(&w2t[j]) {
            *s = hidden[j].mul_add(*w, *s);
        }
    }
    let mut out = [0.0; OUTPUTS];
    for k in 0..OUTPUTS {
        out[k] = (acc[0][k] + acc[1][k]) + (acc[2][k] + acc[3][k]) + tail[k] + b2[k];
    }
    out
}

/// Numerically stable softmax.
#[inline]
pub fn softmax(logits: &[f64; OUTPUTS], probs: &mut [f64; OUTPUTS]) {
    let max = logits.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    // The exponentials in a pass of their own, so that they vectorise.
    for k in 0..OUTPUTS {
        probs[k] = fastmath::exp(logits[k] - max);
    }
    let mut sum = 0.0;
    for p in probs.iter() {
        sum += p;
    }
    let inv = 1.0 / sum;
    probs.iter_mut().for_each(|p| *p *= inv);
}

/// Draws an action from `probs` with one uniform draw.
#[inline]
pub fn sample(probs: &[f64; OUTPUTS], rng: &mut Rng) -> usize {
    let u = rng.uniform();
    let mut acc = 0.0;
    for (k, p) in probs.iter().enumerate().take(OUTPUTS - 1) {
        acc += p;
        if u < acc {
            return k;
        }
    }
    OUTPUTS - 1
}

/// The most likely action (ties go to the earlier action in ACTIONS order).
#[inline]
pub fn greedy(probs: &[f64; OUTPUTS]) -> usize {
    let mut best = 0;
    for k in 1..OUTPUTS {
        if probs[k] > probs[best] {
            best = k;
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    fn log_mu(shape: &Shape, theta: &[f64], x: &[f64], action: usize) -> f64 {
        let mut h = vec![0.0; shape.hidden];
        let mut p = [0.0; OUTPUTS];
        Policy::new(*shape, theta).forward(x, &mut h, &mut p);
        p[action].ln()
    }

    /// grad log mu against central finite differences, on random parameters
    /// (scale 1, so tanh is well into its curved part) and random inputs.
    /// Tolerance: relative error 1e-6 on components above 1e-4 in size,
    /// absolute 1e-8 below (step 1e-5: truncation error ~1e-10).
    #[test]
    fn score_matches_finite_differences() {
        let mut rng = Rng::new(42, 0);
        for trial in 0..20 {
            let shape = Shape { inputs: 3 + trial % 5, hidden: 2 + trial % 7 };
            let theta = shape.init(1.0, &mut rng);
            let x: Vec<f64> = (0..shape.inputs).map(|_| rng.uniform_in(-1.0, 1.0)).collect();
            let action = rng.below(4) as usize;
            let mut h = vec![0.0; shape.hidden];
            let mut p = [0.0; OUTPUTS];
            Policy::new(shape, &theta).forward(&x, &mut h, &mut p);
            let mut grad = vec![0.0; shape.params()];
            shape.add_score(&theta, &x, &h, &p, action, 1.0, &mut grad);
            let eps = 1e-5;
            for k in 0..shape.params() {
                let mut plus = theta.clone();
                plus[k] += eps;
                let mut minus = theta.clone();
                minus[k] -= eps;
                let fd = (log_mu(&shape, &plus, &x, action) - log_mu(&shape, &minus, &x, action)) / (2.0 * eps);
                let err = (fd - grad[k]).abs();
                if fd.abs() > 1e-4 {
                    assert!(err / fd.abs() < 1e-6, "trial {trial} param {k}: {} vs {fd}", grad[k]);
                } else {
                    assert!(err < 1e-8, "trial {trial} param {k}: {} vs {fd}", grad[k]);
                }
            }
        }
    }

    /// The logit kernel sums as `fastmath::dot` does, for every tail length.
    #[test]
    fn logits_equal_dot_products_bit_for_bit() {
        let mut rng = Rng::new(9, 0);
        for hidden in [1, 3, 4, 5, 8, 11, 48, 64, 67] {
            let shape = Shape { inputs: 2, hidden };
            let theta = shape.init(1.0, &mut rng);
            let net = Policy::new(shape, &theta);
            let h: Vec<f64> = (0..hidden).map(|_| rng.uniform_in(-1.0, 1.0)).collect();
            let (w2, b2) = (&theta[shape.w2()], &theta[shape.b2()]);
            let got = logits(&net.w2t, &h, b2);
            for k in 0..OUTPUTS {
                let want = fastmath::dot(&w2[k * hidden..(k + 1) * hidden], &h) + b2[k];
                assert_eq!(got[k].to_bits(), want.to_bits(), "hidden {hidden}, output {k}");
            }
        }
    }

    #[test]
    fn softmax_is_stable_for_huge_logits() {
        let mut p = [0.0; OUTPUTS];
        softmax(&[1000.0, 999.0, -1000.0, 0.0], &mut p);
        assert!(p.iter().all(|x| x.is_finite()));
        assert!((p.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        assert!(p[0] > p[1] && p[1] > p[3]);
    }

    #[test]
    fn sampling_follows_probabilities() {
        let mut rng = Rng::new(5, 0);
        let probs = [0.1, 0.2, 0.3, 0.4];
        let mut counts = [0usize; 4];
        for _ in 0..40_000 {
            counts[sample(&probs, &mut rng)] += 1;
        }
        for (c, p) in counts.iter().zip(probs) {
            assert!((*c as f64 / 40_000.0 - p).abs() < 0.01, "{counts:?}");
        }
        assert_eq!(greedy(&probs), 3);
    }
}
