//! Gradients checked against central finite differences.

/// Asserts that `analytic` is the gradient of `value` at `theta`: every
/// entry within 1e-5 of the largest (at least 1) of the central
/// differences (step 1e-6), and that largest above `min_size`, so that a
/// vanished gradient does not pass. `what` names the case in a failure.
pub fn assert_matches_finite_differences(
    theta: &[f64],
    analytic: &[f64],
    value: impl Fn(&[f64]) -> f64,
    min_size: f64,
    what: &str,
) {
    let h = 1e-6;
    let (mut worst, mut size) = (0.0f64, 0.0f64);
    for i in 0..theta.len() {
        let (mut up, mut down) = (theta.to_vec(), theta.to_vec());
        up[i] += h;
        down[i] -= h;
        let numeric = (value(&up) - value(&down)) / (2.0 * h);
        worst = worst.max((analytic[i] - numeric).abs());
        size = size.max(numeric.abs());
    }
    assert!(size > min_size, "{what}: the gradient vanished");
    assert!(worst <= 1e-5 * size.max(1.0), "{what}: max diff {worst:e} vs size {size:e}");
}
