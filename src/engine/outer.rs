//! The weight-gradient products of the fast estimate: out = a^T b, i.e.
//! out[r][c] = sum_k a[k][r] b[k][c], for a (n x rows) and b (n x cols) in
//! row-major order. Every sum is taken in k order whatever the blocking, so
//! the result does not depend on the shapes, the block sizes or the CPU.
//! (Plain multiplies and adds: with `mul_add` the compiler left these
//! blocks scalar.)
//!
//! A block keeps its accumulators in registers over k and vectorises along
//! whichever side is contiguous and wide: along b's columns when `rows` is
//! small (W2: four outputs by H hidden), along a's rows when `rows` is a
//! multiple of 8 (W1: H hidden by I inputs, where I is often not).

use std::sync::atomic::AtomicBool;

use super::{Interrupted, check_stop};

/// Shape of a product: (n, rows, cols).
pub type Dims = (usize, usize, usize);

/// out = a^T b (see the module). `stop` is looked at once per block.
pub fn outer_sum(
    out: &mut [f64],
    a: &[f64],
    b: &[f64],
    dims: Dims,
    stop: Option<&AtomicBool>,
) -> Result<(), Interrupted> {
    let (_, rows, _) = dims;
    if rows >= 8 && rows % 8 == 0 { along_rows(out, a, b, dims, stop) } else { along_cols(out, a, b, dims, stop) }
}

/// Blocks of 8 rows (two AVX2 vectors of a) x 4 columns (broadcasts of b).
fn along_rows(out: &mut [f64], a: &[f64], b: &[f64], dims: Dims, stop: Option<&AtomicBool>) -> Result<(), Interrupted> {
    let (_, rows, cols) = dims;
    for r0 in (0..rows).step_by(8) {
        for c0 in (0..cols).step_by(4) {
            check_stop(stop)?;
            match cols - c0 {
                1 => rows_block::<1>(out, a, b, dims, (r0, c0)),
                2 => rows_block::<2>(out, a, b, dims, (r0, c0)),
                3 => rows_block::<3>(out, a, b, dims, (r0, c0)),
                _ => rows_block::<4>(out, a, b, dims, (r0, c0)),
            }
        }
    }
    Ok(())
}

/// One block of 8 rows x C columns of [`along_rows`].
// Never inlined, and on fixed-size arrays: inlined, or on slices whose
// length the optimiser had to prove, the block was vectorised in the bench
// binary and left scalar in `sweep`, depending on unrelated code.
#[inline(never)]
fn rows_block<const C: usize>(out: &mut [f64], a: &[f64], b: &[f64], (n, rows, cols): Dims, (r0, c0): (usize, usize)) {
    let mut acc = [[0.0f64; 8]; C];
    for k in 0..n {
        // Fixed-size arrays, so that no length is left for the optimiser to
        // prove: with slices the same code was vectorised in one binary and
        // left scalar in another.
        let (Some(ak), Some(bk)) = (a[k * rows + r0..].first_chunk::<8>(), b[k * cols + c0..].first_chunk::<C>())
        else {
            unreachable!("blocks lie inside the matrices")
        };
        for c in 0..C {
            let bc = bk[c];
            for r in 0..8 {
                acc[c][r] += ak[r] * bc;
            }
        }
    }
    for (dc, acc_c) in acc.iter().enumerate() {
        for (dr, &s) in acc_c.iter().enumerate() {
            out[(r0 + dr) * cols + c0 + dc] = s;
        }
    }
}

/// Blocks of 4 rows (broadcasts of a) x 8 columns (two AVX2 vectors of b);
/// edges take a plain path with the same order of addition.
fn along_cols(out: &mut [f64], a: &[f64], b: &[f64], dims: Dims, stop: Option<&AtomicBool>) -> Result<(), Interrupted> {
    let (n, rows, cols) = dims;
    for r0 in (0..rows).step_by(4) {
        let height = (rows - r0).min(4);
        for c0 in (0..cols).step_by(8) {
            check_stop(stop)?;
            let width = (cols - c0).min(8);
            let block = if (height, width) == (4, 8) {
                cols_block(a, b, dims, (r0, c0))
            } else {
                let mut acc = [[0.0f64; 8]; 4];
                for k in 0..n {
                    let bk = &b[k * cols + c0..k * cols + c0 + width];
                    for (dr, row) in acc.iter_mut().enumerate().take(height) {
                        let ar = a[k * rows + r0 + dr];
                        for (s, bq) in row.iter_mut().zip(bk) {
                            *s += ar * bq;
                        }
                    }
                }
                acc
            };
            for (dr, row) in block.iter().enumerate().take(height) {
                let at = (r0 + dr) * cols + c0;
                out[at..at + width].copy_from_slice(&row[..width]);
            }
        }
    }
    Ok(())
}

/// One full 4 x 8 block of [`along_cols`].
#[inline(never)]
fn cols_block(a: &[f64], b: &[f64], (n, rows, cols): Dims, (r0, c0): (usize, usize)) -> [[f64; 8]; 4] {
    let mut acc = [[0.0f64; 8]; 4];
    for k in 0..n {
        // Fixed-size arrays, as in `rows_block`.
        let (Some(ak), Some(bk)) = (a[k * rows + r0..].first_chunk::<4>(), b[k * cols + c0..].first_chunk::<8>())
        else {
            unreachable!("blocks lie inside the matrices")
        };
        for r in 0..4 {
            let ar = ak[r];
            for c in 0..8 {
                acc[r][c] += ar * bk[c];
            }
        }
    }
    acc
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::rng::Rng;

    /// Every blocking gives the naive k-ordered sums bit for bit, on shapes
    /// with and without edges on either side.
    #[test]
    fn blocks_equal_the_naive_sums_bit_for_bit() {
        let mut rng = Rng::new(3, 0);
        for (n, rows, cols) in [(37, 48, 16), (5, 64, 18), (9, 4, 48), (11, 4, 13), (3, 7, 5), (1, 16, 1), (0, 8, 4)] {
            let a: Vec<f64> = (0..n * rows).map(|_| rng.uniform_in(-1.0, 1.0)).collect();
            let b: Vec<f64> = (0..n * cols).map(|_| rng.uniform_in(-1.0, 1.0)).collect();
            let mut out = vec![f64::NAN; rows * cols];
            assert!(outer_sum(&mut out, &a, &b, (n, rows, cols), None).is_ok());
            for r in 0..rows {
                for c in 0..cols {
                    let mut s = 0.0;
                    for k in 0..n {
                        s += a[k * rows + r] * b[k * cols + c];
                    }
                    assert_eq!(out[r * cols + c].to_bits(), s.to_bits(), "({n}, {rows}, {cols}) at ({r}, {c})");
                }
            }
        }
    }
}
