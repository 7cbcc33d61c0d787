//! softmax(scale q k^T) v on the CPU without the [queries x keys] score matrix: keys and
//! values are taken a block at a time and each query row keeps a running maximum, a running
//! sum and its weighted values (the online softmax of flash attention). Memory is the output
//! plus one block of scores per parallel task, so it grows linearly with the tokens; the
//! scores never leave the cache, where the matrix route wrote and re-read them (92 MB per
//! cross-task attention layer of the embedded model at 640x480) and faulted in a fresh
//! buffer for each.
//!
//! Forward only: [`crate::attention::attend`] uses it when no gradient is being recorded.

use multiversion::multiversion;
#[cfg(target_arch = "x86_64")]
use pulp::{f32x8, x86::V3};
use rayon::prelude::*;

#[cfg(target_arch = "x86_64")]
use crate::kernels::exp_f32x8;
use crate::kernels::{exp, sum8};

/// Query rows that share each loaded key and value (a register tile): 6 rows x 16 keys are
/// 12 AVX2 accumulators, enough independent multiply-adds to cover their latency (4 rows
/// were 8; docs/measurements.md).
const ROWS: usize = 6;
/// Keys per block: the block's keys (transposed) and values stay in the L1 / L2 cache.
const KEYS: usize = 256;
/// Query rows per parallel task, a multiple of [`ROWS`].
const TASK_ROWS: usize = 36;

/// One (sample, head) pair's keys and values.
struct Head<'a> {
    /// Keys transposed, `[dim, keys]`: a query row's scores against a block are then
    /// `dim` vectorised multiply-adds over contiguous keys.
    kt: &'a [f32],
    /// Values, `[keys, dim]`.
    v: &'a [f32],
    keys: usize,
    dim: usize,
}

/// softmax(scale q k^T) v for `pairs` (sample, head) pairs: `q` is `[pairs, n, dim]`, `k`
/// and `v` are `[kv_pairs, m, dim]`, and pair `p` attends to the keys and values of pair
/// `p % kv_pairs` (`kv_pairs` divides `pairs`: the two task halves of a cross-task batch
/// share one set without a copy). The result is `[pairs, n, dim]`. Each output row is the
/// one of the plain formula up to rounding (the maximum and sum are accumulated block by
/// block). `n`, `m` and `dim` must be positive.
pub fn flash_attention(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    (pairs, kv_pairs): (usize, usize),
    (n, m, dim): (usize, usize, usize),
    scale: f32,
) -> Vec<f32> {
    debug_assert!(n > 0 && m > 0 && dim > 0 && kv_pairs > 0 && pairs % kv_pairs == 0);
    debug_assert!(q.len() == pairs * n * dim && k.len() == kv_pairs * m * dim);
    let mut kt = vec![0f32; k.len()];
    kt.par_chunks_mut(m * dim)
        .zip(k.par_chunks(m * dim))
        .for_each(|(t, k)| {
            for (j, row) in k.chunks_exact(dim).enumerate() {
                for (d, &x) in row.iter().enumerate() {
                    t[d * m + j] = x;
                }
            }
        });
    let mut out = vec![0f32; q.len()];
    out.par_chunks_mut(n * dim)
        .zip(q.par_chunks(n * dim))
        .enumerate()
        .for_each(|(p, (o, q))| {
            let kv = p % kv_pairs;
            let head = Head {
                kt: &kt[kv * m * dim..(kv + 1) * m * dim],
                v: &v[kv * m * dim..(kv + 1) * m * dim],
                keys: m,
                dim,
            };
            o.par_chunks_mut(TASK_ROWS * dim)
                .zip(q.par_chunks(TASK_ROWS * dim))
                .for_each(|(o, q)| query_rows(&head, q, o, scale));
        });
    out
}

/// The rows of one task, [`ROWS`] at a time. Compiled for AVX-512 and AVX2 + FMA as well as
/// the baseline, picked at run time.
#[multiversion(targets("x86_64+avx512f+avx512bw+avx512dq+avx512vl", "x86_64+avx2+fma"))]
fn query_rows(head: &Head, q: &[f32], o: &mut [f32], scale: f32) {
    // The head width stays a run-time value: loops of a known length of 16 were unrolled
    // into scalar code.
    let dim = head.dim;
    let mut scores = vec![0f32; ROWS * KEYS];
    // The same probabilities key by key, `[KEYS, ROWS]`.
    let mut by_key = vec![0f32; KEYS * ROWS];
    let mut qs = vec![0f32; ROWS * dim];
    for (o, q) in o.chunks_mut(ROWS * dim).zip(q.chunks(ROWS * dim)) {
        let rows = q.len() / dim;
        for (s, &x) in qs.iter_mut().zip(q) {
            *s = x * scale;
        }
        o.fill(0.0);
        let mut max = [f32::NEG_INFINITY; ROWS];
        let mut sum = [0f32; ROWS];
        for j0 in (0..head.keys).step_by(KEYS) {
            let kb = KEYS.min(head.keys - j0);
            block_scores(head, &qs[..rows * dim], j0, kb, &mut scores);
            for r in 0..rows {
                let s = &mut scores[r * KEYS..r * KEYS + kb];
                let (new_max, block_sum) = softmax_terms(s, max[r]);
                // The first block: exp(-inf) is 0 here (clamped to e^-87), and so are the
                // sum and the values so far.
                let carry = exp(max[r] - new_max);
                max[r] = new_max;
                sum[r] = sum[r] * carry + block_sum;
                for x in &mut o[r * dim..(r + 1) * dim] {
                    *x *= carry;
                }
            }
            let v = &head.v[j0 * dim..(j0 + kb) * dim];
            if rows == ROWS && add_values_simd(o, &scores, v, dim) {
                continue;
            }
            if rows == ROWS && dim.is_multiple_of(LANES) {
                for j in 0..kb {
                    for r in 0..ROWS {
                        by_key[j * ROWS + r] = scores[r * KEYS + j];
                    }
                }
                add_values_tiled(o, &by_key[..kb * ROWS], v, dim);
            } else {
                for (j, vrow) in v.chunks_exact(dim).enumerate() {
                    for r in 0..rows {
                        let p = scores[r * KEYS + j];
                        for (x, &y) in o[r * dim..(r + 1) * dim].iter_mut().zip(vrow) {
                            *x += p * y;
                        }
                    }
                }
            }
        }
        for r in 0..rows {
            let inv = 1.0 / sum[r];
            for x in &mut o[r * dim..(r + 1) * dim] {
                *x *= inv;
            }
        }
    }
}

/// One row of a block's scores replaced by exp(score - new maximum), where the new maximum
/// is that of the row so far (`max`) and of these scores; returns it and the sum of the
/// exponentials. In AVX2 registers where the CPU has them and the block is whole vectors.
fn softmax_terms(s: &mut [f32], max: f32) -> (f32, f32) {
    #[cfg(target_arch = "x86_64")]
    if s.len().is_multiple_of(8) {
        if let Some(simd) = V3::try_new() {
            return simd.vectorize(|| softmax_terms_v3(simd, s, max));
        }
    }
    let new_max = s.iter().fold(max, |a, &b| a.max(b));
    for x in s.iter_mut() {
        *x = exp(*x - new_max);
    }
    (new_max, sum8(s))
}

#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn softmax_terms_v3(simd: V3, s: &mut [f32], max: f32) -> (f32, f32) {
    let (lanes, _) = s.as_chunks_mut::<8>();
    let mut m = simd.splat_f32x8(max);
    for x in lanes.iter() {
        m = simd.max_f32x8(m, pulp::cast(*x));
    }
    let m: [f32; 8] = pulp::cast(m);
    let new_max = m.iter().fold(max, |a, &b| a.max(b));
    let shift = simd.splat_f32x8(new_max);
    let mut total = [simd.splat_f32x8(0.0); 2];
    for (i, x) in lanes.iter_mut().enumerate() {
        let e = exp_f32x8(simd, simd.sub_f32x8(pulp::cast(*x), shift));
        total[i % 2] = simd.add_f32x8(total[i % 2], e);
        *x = pulp::cast(e);
    }
    let total: [f32; 8] = pulp::cast(simd.add_f32x8(total[0], total[1]));
    (new_max, total.iter().sum())
}

/// Keys per register tile of `block_scores_tiled`: two 8-lane vectors per query row.
#[cfg(target_arch = "x86_64")]
const SCORE_KEYS: usize = 16;

/// `scores[r * KEYS + j] = q[r] . k[j0 + j]` for the rows of `qs` (`[rows, dim]`, already
/// scaled) and the `kb` keys of the block at `j0`.
fn block_scores(head: &Head, qs: &[f32], j0: usize, kb: usize, scores: &mut [f32]) {
    let rows = qs.len() / head.dim;
    #[cfg(target_arch = "x86_64")]
    if rows == ROWS && kb.is_multiple_of(SCORE_KEYS) {
        if let Some(simd) = V3::try_new() {
            return simd.vectorize(|| block_scores_tiled(simd, head, qs, j0, kb, scores));
        }
    }
    let dim = head.dim;
    for r in 0..rows {
        let s = &mut scores[r * KEYS..r * KEYS + kb];
        s.fill(0.0);
        for d in 0..dim {
            let qd = qs[r * dim + d];
            let kt = &head.kt[d * head.keys + j0..d * head.keys + j0 + kb];
            for (s, &k) in s.iter_mut().zip(kt) {
                *s += qd * k;
            }
        }
    }
}

/// [`block_scores`] for [`ROWS`] rows in a [`ROWS`] x [`SCORE_KEYS`] tile of AVX2 registers:
/// each loaded piece of the transposed keys serves every row, and the scores are stored once
/// instead of once per head dimension. LLVM left the same tile, written as arrays, partly
/// scalar (docs/measurements.md).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn block_scores_tiled(simd: V3, head: &Head, qs: &[f32], j0: usize, kb: usize, scores: &mut [f32]) {
    let dim = head.dim;
    for j in (0..kb).step_by(SCORE_KEYS) {
        let mut acc = [[simd.splat_f32x8(0.0); 2]; ROWS];
        for d in 0..dim {
            let at = d * head.keys + j0 + j;
            let (keys, _) = head.kt[at..at + SCORE_KEYS].as_chunks::<8>();
            let (k0, k1): (f32x8, f32x8) = (pulp::cast(keys[0]), pulp::cast(keys[1]));
            for (r, a) in acc.iter_mut().enumerate() {
                let q = simd.splat_f32x8(qs[r * dim + d]);
                a[0] = simd.mul_add_f32x8(q, k0, a[0]);
                a[1] = simd.mul_add_f32x8(q, k1, a[1]);
            }
        }
        for (r, a) in acc.iter().enumerate() {
            let out = &mut scores[r * KEYS + j..r * KEYS + j + SCORE_KEYS];
            let (out, _) = out.as_chunks_mut::<8>();
            out[0] = pulp::cast(a[0]);
            out[1] = pulp::cast(a[1]);
        }
    }
}

/// `o[r] += sum over the block's keys j of scores[r * KEYS + j] v[j]` for the [`ROWS`] rows
/// of `o` in AVX2 registers, when the CPU has them and `dim` is a multiple of 16 (else
/// false, nothing done): a [`ROWS`] x 16 tile of the output takes each value row's two loads
/// for four rows.
fn add_values_simd(o: &mut [f32], scores: &[f32], v: &[f32], dim: usize) -> bool {
    #[cfg(target_arch = "x86_64")]
    if dim.is_multiple_of(16) {
        if let Some(simd) = V3::try_new() {
            simd.vectorize(|| add_values_tiled_v3(simd, o, scores, v, dim));
            return true;
        }
    }
    // Without AVX2, for other widths and on other architectures the caller's loops run.
    let _ = (o, scores, v, dim);
    false
}

#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn add_values_tiled_v3(simd: V3, o: &mut [f32], scores: &[f32], v: &[f32], dim: usize) {
    for c in (0..dim).step_by(16) {
        let mut acc = [[simd.splat_f32x8(0.0); 2]; ROWS];
        for (r, a) in acc.iter_mut().enumerate() {
            let (piece, _) = o[r * dim + c..r * dim + c + 16].as_chunks::<8>();
            *a = [pulp::cast(piece[0]), pulp::cast(piece[1])];
        }
        for (j, vrow) in v.chunks_exact(dim).enumerate() {
            let (piece, _) = vrow[c..c + 16].as_chunks::<8>();
            let (v0, v1): (f32x8, f32x8) = (pulp::cast(piece[0]), pulp::cast(piece[1]));
            for (r, a) in acc.iter_mut().enumerate() {
                let p = simd.splat_f32x8(scores[r * KEYS + j]);
                a[0] = simd.mul_add_f32x8(p, v0, a[0]);
                a[1] = simd.mul_add_f32x8(p, v1, a[1]);
            }
        }
        for (r, a) in acc.iter().enumerate() {
            let (piece, _) = o[r * dim + c..r * dim + c + 16].as_chunks_mut::<8>();
            piece[0] = pulp::cast(a[0]);
            piece[1] = pulp::cast(a[1]);
        }
    }
}

/// Output columns per register tile of [`add_values_tiled`].
const LANES: usize = 8;

/// o[r] += sum over the block's keys j of p[j][r] v[j], for the [`ROWS`] rows of `o`
/// (`[ROWS, dim]`, `dim` a multiple of [`LANES`]; `p` is `[keys, ROWS]`): a [`ROWS`] x
/// [`LANES`] tile of the output stays in registers while every key adds to it, four
/// independent accumulators for each loaded piece of a value row. Written as a plain loop
/// over a row's width, the same sum came out scalar.
#[inline(always)]
fn add_values_tiled(o: &mut [f32], p: &[f32], v: &[f32], dim: usize) {
    for c in (0..dim).step_by(LANES) {
        let mut acc = [[0f32; LANES]; ROWS];
        for (r, a) in acc.iter_mut().enumerate() {
            a.copy_from_slice(&o[r * dim + c..r * dim + c + LANES]);
        }
        for (vrow, pj) in v.chunks_exact(dim).zip(p.chunks_exact(ROWS)) {
            // A local copy, as in the convolution's tile: read through the slice, this loop
            // stayed scalar.
            let mut vv = [0f32; LANES];
            vv.copy_from_slice(&vrow[c..c + LANES]);
            for (a, &pr) in acc.iter_mut().zip(pj) {
                for (x, &y) in a.iter_mut().zip(&vv) {
                    *x += pr * y;
                }
            }
        }
        for (r, a) in acc.iter().enumerate() {
            o[r * dim + c..r * dim + c + LANES].copy_from_slice(a);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The plain formula in f64.
    fn reference(
        q: &[f32],
        k: &[f32],
        v: &[f32],
        (n, m, d): (usize, usize, usize),
        scale: f32,
    ) -> Vec<f32> {
        let mut out = vec![0f32; n * d];
        for i in 0..n {
            let s: Vec<f64> = (0..m)
                .map(|j| {
                    (0..d)
                        .map(|c| q[i * d + c] as f64 * k[j * d + c] as f64)
                        .sum::<f64>()
                        * scale as f64
                })
                .collect();
            let max = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let e: Vec<f64> = s.iter().map(|x| (x - max).exp()).collect();
            let total: f64 = e.iter().sum();
            for c in 0..d {
                out[i * d + c] =
                    ((0..m).map(|j| e[j] * v[j * d + c] as f64).sum::<f64>() / total) as f32;
            }
        }
        out
    }

    fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
        a.iter()
            .zip(b)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max)
    }

    fn noise(len: usize, seed: u32, amplitude: f32) -> Vec<f32> {
        let mut x = seed.wrapping_mul(2_654_435_761).max(1);
        (0..len)
            .map(|_| {
                x ^= x << 13;
                x ^= x >> 17;
                x ^= x << 5;
                (x as f32 / u32::MAX as f32 * 2.0 - 1.0) * amplitude
            })
            .collect()
    }

    #[test]
    fn equals_the_plain_formula_across_blocks_rows_and_widths() {
        // Key counts below, at and across the block size; row counts that leave remainders
        // of the register tile and of a task; the specialised widths and another one.
        for (pairs, n, m, d) in [
            (2, 37, 53, 16),
            (1, 70, 256, 32),
            (3, 5, 600, 64),
            (1, 33, 257, 8),
            (2, 40, 528, 16),
            (1, 1, 1, 3),
        ] {
            let q = noise(pairs * n * d, 1, 2.0);
            let k = noise(pairs * m * d, 2, 2.0);
            let v = noise(pairs * m * d, 3, 1.0);
            let ours = flash_attention(&q, &k, &v, (pairs, pairs), (n, m, d), 0.35);
            for p in 0..pairs {
                let want = reference(
                    &q[p * n * d..(p + 1) * n * d],
                    &k[p * m * d..(p + 1) * m * d],
                    &v[p * m * d..(p + 1) * m * d],
                    (n, m, d),
                    0.35,
                );
                let e = max_abs_diff(&ours[p * n * d..(p + 1) * n * d], &want);
                assert!(e < 2e-6, "pairs {pairs} n {n} m {m} d {d}: {e}");
            }
        }
    }

    /// Four query pairs on two key-value pairs: pair p reads set p % 2, as if each set were
    /// repeated.
    #[test]
    fn query_pairs_share_keys_and_values() {
        let (n, m, d) = (9, 40, 16);
        let q = noise(4 * n * d, 7, 2.0);
        let k = noise(2 * m * d, 8, 2.0);
        let v = noise(2 * m * d, 9, 1.0);
        let shared = flash_attention(&q, &k, &v, (4, 2), (n, m, d), 0.4);
        let repeat = |x: &[f32]| [x, x].concat();
        let repeated = flash_attention(&q, &repeat(&k), &repeat(&v), (4, 4), (n, m, d), 0.4);
        assert_eq!(shared, repeated);
    }

    #[test]
    fn large_scores_do_not_overflow() {
        // Scores of several hundred: the running maximum keeps every exponential <= 1, in the
        // register tile and in the loop for the rows left over.
        let (n, m, d) = (ROWS + 1, 300, 16);
        let q = noise(n * d, 4, 30.0);
        let k = noise(m * d, 5, 30.0);
        let v = noise(m * d, 6, 1.0);
        let ours = flash_attention(&q, &k, &v, (1, 1), (n, m, d), 1.0);
        let want = reference(&q, &k, &v, (n, m, d), 1.0);
        assert!(ours.iter().all(|x| x.is_finite()));
        let e = max_abs_diff(&ours, &want);
        assert!(e < 1e-5, "{e}");
    }
}
