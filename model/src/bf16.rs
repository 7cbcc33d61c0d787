//! Matrix products with bf16 operands and f32 sums, for `--dtype bf16` ([`crate::precision`])
//! on CPUs with AVX512-BF16.
//!
//! `vdpbf16ps` multiplies 32 bf16 pairs and adds them into 16 f32 lanes in one instruction:
//! twice the products of an f32 fused multiply-add of the same width. Both operands are
//! rounded to bf16 (nearest even, 8 significant bits); every sum stays f32, as in PyTorch's
//! bf16 on oneDNN. The layout follows the instruction: one operand ([`Bf16Rows`]) holds, per
//! row, the pairs (k = 2p, 2p + 1) broadcast one at a time; the other ([`Bf16Panels`]) holds
//! panels of [`NR`] columns, each pair of rows interleaved per column.

use multiversion::multiversion;
use rayon::prelude::*;

/// Rows of the broadcast operand per register tile: 12 x 2 accumulators, two panel vectors
/// and a broadcast fit AVX-512's 32 registers.
const MR: usize = 12;
/// Columns per panel: two 16-lane vectors.
pub const NR: usize = 32;
/// Panels one packing task fills.
const PACK_PANELS: usize = 64;

/// Whether this CPU has native bf16 dot products (AVX512F with AVX512-BF16).
pub fn native_bf16() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bf16")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// `x` rounded to bf16 (nearest, ties to even), as its 16 bits; NaN stays a quiet NaN.
#[inline(always)]
pub fn to_bf16(x: f32) -> u16 {
    let bits = x.to_bits();
    let rounded = (bits.wrapping_add(0x7fff + ((bits >> 16) & 1)) >> 16) as u16;
    if x.is_nan() {
        ((bits >> 16) as u16) | 0x40
    } else {
        rounded
    }
}

/// The f32 value of bf16 bits.
pub fn from_bf16(h: u16) -> f32 {
    f32::from_bits(u32::from(h) << 16)
}

#[inline(always)]
fn pair(lo: f32, hi: f32) -> u32 {
    u32::from(to_bf16(lo)) | (u32::from(to_bf16(hi)) << 16)
}

/// The broadcast operand: a `[rows, k]` matrix as bf16 pairs along k, row by row, rows padded
/// with zeros to a whole register tile.
#[derive(Debug, Clone)]
pub struct Bf16Rows {
    rows: usize,
    k: usize,
    pairs: usize,
    data: Vec<u32>,
}

impl Bf16Rows {
    /// From a row-major `[rows, k]` f32 matrix.
    pub fn new(a: &[f32], rows: usize, k: usize) -> Self {
        assert_eq!(
            a.len(),
            rows * k,
            "Bf16Rows: {rows} x {k} from {} values",
            a.len()
        );
        let pairs = k.div_ceil(2);
        let mut data = vec![0u32; rows.div_ceil(MR) * MR * pairs];
        if pairs > 0 {
            data.par_chunks_mut(pairs)
                .zip(a.par_chunks(k))
                .for_each(|(out, row)| row_pairs(out, row));
        }
        Self {
            rows,
            k,
            pairs,
            data,
        }
    }

    pub fn rows(&self) -> usize {
        self.rows
    }
}

/// The panel operand: a `[k, cols]` matrix as panels of [`NR`] columns, each holding, pair
/// after pair of rows (2p, 2p + 1), the NR columns' two values; columns past `cols` are zero.
#[derive(Debug, Clone)]
pub struct Bf16Panels {
    cols: usize,
    k: usize,
    data: Vec<u32>,
}

impl Bf16Panels {
    /// From a row-major `[k, cols]` f32 matrix (im2col columns, a sample's input planes).
    pub fn from_rows(b: &[f32], k: usize, cols: usize) -> Self {
        assert_eq!(
            b.len(),
            k * cols,
            "Bf16Panels: {k} x {cols} from {} values",
            b.len()
        );
        let pairs = k.div_ceil(2);
        let mut data = vec![0u32; cols.div_ceil(NR) * pairs * NR];
        if pairs > 0 {
            // Groups of panels, so that each task reads whole stretches of rows (one row
            // per panel and pair walked a new page per read on wide matrices).
            data.par_chunks_mut(PACK_PANELS * pairs * NR)
                .enumerate()
                .for_each(|(g, group)| {
                    let c0 = g * PACK_PANELS * NR;
                    let span = (PACK_PANELS * NR).min(cols - c0);
                    for p in 0..pairs {
                        let lo = &b[2 * p * cols + c0..][..span];
                        let hi = (2 * p + 1 < k).then(|| &b[(2 * p + 1) * cols + c0..][..span]);
                        for (jj, panel) in group.chunks_exact_mut(pairs * NR).enumerate() {
                            let cs = jj * NR..(jj * NR + NR).min(span);
                            let out = &mut panel[p * NR..][..cs.len()];
                            match hi {
                                Some(hi) => {
                                    for ((o, &l), &h) in
                                        out.iter_mut().zip(&lo[cs.clone()]).zip(&hi[cs])
                                    {
                                        *o = pair(l, h);
                                    }
                                }
                                None => {
                                    for (o, &l) in out.iter_mut().zip(&lo[cs]) {
                                        *o = pair(l, 0.0);
                                    }
                                }
                            }
                        }
                    }
                });
        }
        Self { cols, k, data }
    }

    /// From a `[k, cols]` matrix that exists only inside `src`: row t, column c is
    /// `src[row_start[t] + col_start[c]]` (the im2col columns of a convolution, read straight
    /// from its padded input: `row_start` per tap, `col_start` per output pixel).
    pub fn gathered(src: &[f32], row_start: &[usize], col_start: &[usize]) -> Self {
        let (k, cols) = (row_start.len(), col_start.len());
        let pairs = k.div_ceil(2);
        let mut data = vec![0u32; cols.div_ceil(NR) * pairs * NR];
        if pairs > 0 {
            data.par_chunks_mut(pairs * NR)
                .zip(col_start.par_chunks(NR))
                .for_each(|(panel, starts)| gather_panel(panel, src, row_start, starts));
        }
        Self { cols, k, data }
    }

    /// From a row-major `[cols, k]` f32 matrix, the transpose of the operand (a linear
    /// layer's weight `[out, in]`, for `x W^T`).
    pub fn from_columns(bt: &[f32], cols: usize, k: usize) -> Self {
        assert_eq!(
            bt.len(),
            k * cols,
            "Bf16Panels: {cols} x {k} from {} values",
            bt.len()
        );
        let pairs = k.div_ceil(2);
        let mut data = vec![0u32; cols.div_ceil(NR) * pairs * NR];
        if pairs > 0 {
            data.par_chunks_mut(pairs * NR)
                .enumerate()
                .for_each(|(j, panel)| {
                    for l in 0..NR.min(cols - j * NR) {
                        let row = &bt[(j * NR + l) * k..][..k];
                        let (whole, last) = row.as_chunks::<2>();
                        for (p, &[lo, hi]) in whole.iter().enumerate() {
                            panel[p * NR + l] = pair(lo, hi);
                        }
                        if let [x] = last {
                            panel[(pairs - 1) * NR + l] = pair(*x, 0.0);
                        }
                    }
                });
        }
        Self { cols, k, data }
    }

    pub fn cols(&self) -> usize {
        self.cols
    }
}

/// One panel of [`Bf16Panels::gathered`]: columns `starts` (at most [`NR`]) of every row.
/// Compiled for AVX-512 and AVX2 as well as the baseline and picked at run time, so the
/// rounding runs 16 or 8 values at a time.
#[multiversion(targets("x86_64+avx512f+avx512bw+avx512dq+avx512vl+fma", "x86_64+avx2+fma"))]
fn gather_panel(panel: &mut [u32], src: &[f32], row_start: &[usize], starts: &[usize]) {
    let pairs = row_start.len().div_ceil(2);
    // Columns one apart in `src` (a stretch of one output row at stride 1) read as slices,
    // which vectorises; others one by one.
    let run = starts.windows(2).all(|w| w[1] == w[0] + 1);
    let (taps, last) = row_start.as_chunks::<2>();
    for (out, &[t0, t1]) in panel.chunks_exact_mut(NR).zip(taps) {
        if run {
            let lo = &src[t0 + starts[0]..][..starts.len()];
            let hi = &src[t1 + starts[0]..][..starts.len()];
            for ((o, &l), &h) in out.iter_mut().zip(lo).zip(hi) {
                *o = pair(l, h);
            }
        } else {
            for (o, &c) in out.iter_mut().zip(starts) {
                *o = pair(src[t0 + c], src[t1 + c]);
            }
        }
    }
    if let [t] = last {
        for (o, &c) in panel[(pairs - 1) * NR..].iter_mut().zip(starts) {
            *o = pair(src[t + c], 0.0);
        }
    }
}

/// Row `row` of a [`Bf16Rows`] as its pairs (the last one padded with a zero), vectorised
/// like [`gather_panel`].
#[multiversion(targets("x86_64+avx512f+avx512bw+avx512dq+avx512vl+fma", "x86_64+avx2+fma"))]
fn row_pairs(out: &mut [u32], row: &[f32]) {
    let (whole, last) = row.as_chunks::<2>();
    for (o, &[lo, hi]) in out.iter_mut().zip(whole) {
        *o = pair(lo, hi);
    }
    if let ([x], Some(o)) = (last, out.last_mut()) {
        *o = pair(*x, 0.0);
    }
}

/// Where [`matmul`] writes: row r of the product at `out[r * row_stride..][..cols]`, plus
/// `row_bias[r]` and `col_bias[c]` where given.
pub struct Product<'a> {
    pub out: &'a mut [f32],
    pub row_stride: usize,
    pub row_bias: Option<&'a [f32]>,
    pub col_bias: Option<&'a [f32]>,
}

/// Why [`matmul`] refused.
#[derive(Debug, thiserror::Error)]
pub enum Bf16Error {
    #[error("this CPU has no native bf16 (AVX512-BF16)")]
    NoNativeBf16,
    #[error("bf16 product: {0}")]
    Shape(String),
}

/// `a` `[rows, k]` times `b` `[k, cols]` into `p` (see [`Product`]), in bf16 with f32 sums.
pub fn matmul(a: &Bf16Rows, b: &Bf16Panels, p: Product<'_>) -> Result<(), Bf16Error> {
    if !native_bf16() {
        return Err(Bf16Error::NoNativeBf16);
    }
    let (rows, cols) = (a.rows, b.cols);
    let fits = a.k == b.k
        && p.row_stride >= cols
        && (rows == 0 || p.out.len() >= (rows - 1) * p.row_stride + cols)
        && p.row_bias.is_none_or(|v| v.len() >= rows)
        && p.col_bias.is_none_or(|v| v.len() >= cols);
    if !fits {
        return Err(Bf16Error::Shape(format!(
            "[{rows}, {}] x [{}, {cols}] into {} values at row stride {}",
            a.k,
            b.k,
            p.out.len(),
            p.row_stride
        )));
    }
    if rows == 0 || cols == 0 {
        return Ok(());
    }
    // Tasks of whole register tiles of rows, a few per thread: each streams every panel once
    // and reuses it (from the L2 cache) across its tiles.
    let blocks = rows.div_ceil(MR);
    let tasks = (4 * rayon::current_num_threads()).min(blocks).max(1);
    let group = blocks.div_ceil(tasks) * MR;
    let mut pieces: Vec<(usize, &mut [f32])> = Vec::new();
    let mut rest = p.out;
    let mut r0 = 0;
    while r0 < rows {
        let n = group.min(rows - r0);
        let take = if r0 + n < rows {
            n * p.row_stride
        } else {
            rest.len()
        };
        let (head, tail) = rest.split_at_mut(take);
        pieces.push((r0, head));
        rest = tail;
        r0 += n;
    }
    let (row_bias, col_bias, stride) = (p.row_bias, p.col_bias, p.row_stride);
    pieces.into_par_iter().for_each(|(r0, out)| {
        let n = group.min(rows - r0);
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `native_bf16()` found AVX512F and AVX512-BF16 on this CPU above, the only
        // requirement of the target-feature function; it reads and writes through slices.
        unsafe {
            rows_times_panels(a, b, r0..r0 + n, out, stride, row_bias, col_bias)
        };
    });
    Ok(())
}

/// Rows `rows` of the product (all panels), written into `out` from its start.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
fn rows_times_panels(
    a: &Bf16Rows,
    b: &Bf16Panels,
    rows: std::ops::Range<usize>,
    out: &mut [f32],
    stride: usize,
    row_bias: Option<&[f32]>,
    col_bias: Option<&[f32]>,
) {
    let pairs = a.pairs;
    for (j, panel) in b.data.chunks_exact(pairs * NR).enumerate() {
        let c0 = j * NR;
        let n = NR.min(b.cols - c0);
        for t0 in rows.clone().step_by(MR) {
            let tile = &a.data[t0 * pairs..(t0 + MR) * pairs];
            let sums = register_tile(tile, pairs, panel);
            for (r, row) in sums.iter().enumerate().take(rows.end - t0) {
                let dst = &mut out[(t0 + r - rows.start) * stride + c0..][..n];
                let rb = row_bias.map_or(0.0, |v| v[t0 + r]);
                match col_bias {
                    Some(cb) => {
                        for ((d, &s), &c) in dst.iter_mut().zip(row).zip(&cb[c0..c0 + n]) {
                            *d = s + rb + c;
                        }
                    }
                    None => {
                        for (d, &s) in dst.iter_mut().zip(row) {
                            *d = s + rb;
                        }
                    }
                }
            }
        }
    }
}

/// One register tile: [`MR`] rows of `a` (pairs along k, `pairs` per row) times one panel.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
fn register_tile(a: &[u32], pairs: usize, panel: &[u32]) -> [[f32; NR]; MR] {
    use std::arch::x86_64::{__m512, __m512bh, _mm512_dpbf16_ps, _mm512_set1_epi32};
    let (vectors, _) = panel.as_chunks::<16>();
    let rows: [&[u32]; MR] = std::array::from_fn(|r| &a[r * pairs..(r + 1) * pairs]);
    let vectors = &vectors[..2 * pairs];
    let mut acc: [[__m512; 2]; MR] = bytemuck::Zeroable::zeroed();
    for p in 0..pairs {
        let b0: __m512bh = bytemuck::cast(vectors[2 * p]);
        let b1: __m512bh = bytemuck::cast(vectors[2 * p + 1]);
        for (acc, row) in acc.iter_mut().zip(&rows) {
            let a: __m512bh = bytemuck::cast(_mm512_set1_epi32(row[p] as i32));
            acc[0] = _mm512_dpbf16_ps(acc[0], a, b0);
            acc[1] = _mm512_dpbf16_ps(acc[1], a, b1);
        }
    }
    bytemuck::cast(acc)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(n: usize, seed: usize) -> Vec<f32> {
        (0..n)
            .map(|i| (((i * 7919 + seed * 104_729) % 2001) as f32 / 1000.0) - 1.0)
            .collect()
    }

    fn rounded(x: f32) -> f64 {
        f64::from(from_bf16(to_bf16(x)))
    }

    #[test]
    fn rounding_to_bf16_is_to_nearest_even() {
        assert_eq!(to_bf16(1.0), 0x3f80);
        // 1 + 2^-8 lies halfway between 1 and 1 + 2^-7: ties go to the even 1.
        assert_eq!(from_bf16(to_bf16(1.0 + 1.0 / 256.0)), 1.0);
        assert_eq!(from_bf16(to_bf16(1.0 + 3.0 / 256.0)), 1.0 + 4.0 / 256.0);
        assert_eq!(from_bf16(to_bf16(-2.5)), -2.5);
        assert!(from_bf16(to_bf16(f32::NAN)).is_nan());
        assert_eq!(from_bf16(to_bf16(f32::INFINITY)), f32::INFINITY);
        let worst = values(10_000, 4)
            .iter()
            .map(|&x| ((rounded(x) - f64::from(x)) / f64::from(x).abs().max(1e-30)).abs())
            .fold(0f64, f64::max);
        assert!(worst <= 1.0 / 256.0, "relative rounding error {worst}");
    }

    /// Every shape edge: rows past a register tile, columns past a panel, odd k, a row
    /// stride wider than the product, both biases; against the same bf16-rounded operands
    /// multiplied in f64.
    #[test]
    fn the_product_matches_its_definition_on_rounded_operands() {
        if !native_bf16() {
            let a = Bf16Rows::new(&[1.0], 1, 1);
            let b = Bf16Panels::from_rows(&[1.0], 1, 1);
            let mut out = [0f32];
            let p = Product {
                out: &mut out,
                row_stride: 1,
                row_bias: None,
                col_bias: None,
            };
            assert!(matches!(matmul(&a, &b, p), Err(Bf16Error::NoNativeBf16)));
            return;
        }
        for (rows, k, cols, transposed) in [
            (1, 1, 1, false),
            (13, 7, 33, false),
            (25, 64, 70, true),
            (12, 255, 32, false),
            (40, 1152, 100, true),
        ] {
            let a = values(rows * k, 1);
            let b = values(k * cols, 2);
            let row_bias = values(rows, 3);
            let col_bias = values(cols, 5);
            let stride = cols + 3;
            let packed_b = if transposed {
                let bt: Vec<f32> = (0..cols * k).map(|i| b[(i % k) * cols + i / k]).collect();
                Bf16Panels::from_columns(&bt, cols, k)
            } else {
                Bf16Panels::from_rows(&b, k, cols)
            };
            let mut out = vec![f32::NAN; rows * stride];
            let p = Product {
                out: &mut out,
                row_stride: stride,
                row_bias: Some(&row_bias),
                col_bias: Some(&col_bias),
            };
            matmul(&Bf16Rows::new(&a, rows, k), &packed_b, p).unwrap();
            let mut worst = 0f64;
            for r in 0..rows {
                for c in 0..cols {
                    let want = (0..k)
                        .map(|i| rounded(a[r * k + i]) * rounded(b[i * cols + c]))
                        .sum::<f64>()
                        + f64::from(row_bias[r] + col_bias[c]);
                    worst = worst.max((f64::from(out[r * stride + c]) - want).abs());
                }
                assert!(out[r * stride + cols..(r + 1) * stride]
                    .iter()
                    .all(|v| v.is_nan()));
            }
            assert!(
                worst < 1e-5 * k as f64,
                "{rows} x {k} x {cols}: worst {worst}"
            );
        }
    }

    #[test]
    fn a_product_that_does_not_fit_its_output_is_refused() {
        let a = Bf16Rows::new(&values(6, 1), 2, 3);
        let b = Bf16Panels::from_rows(&values(12, 2), 3, 4);
        let mut out = vec![0f32; 7];
        let p = Product {
            out: &mut out,
            row_stride: 4,
            row_bias: None,
            col_bias: None,
        };
        let refused = matmul(&a, &b, p);
        assert!(refused.is_err(), "{refused:?}");
    }
}
