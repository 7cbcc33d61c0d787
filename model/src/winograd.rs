//! 3x3 convolutions at stride 1 in Winograd's F(2x2, 3x3) form (Lavin and Gray, 2015).
//!
//! Each 2x2 block of output of one channel pair needs 16 multiplications instead of 36: the
//! input's 4x4 tiles and the 3x3 kernels are carried into a common 4x4 domain (`B^T d B` and
//! `G g G^T`), where the convolution becomes 16 independent matrix products over the channels,
//! and the products come back as 2x2 outputs (`A^T m A`). Every transform uses only additions
//! and halvings, so the results differ from a direct sum by rounding only. The products run in
//! gemm ([`crate::layers`] calls candle's matmul on the slabs built here); the transformed
//! input is built for a band of tile rows at a time, so that it stays a few megabytes.
//!
//! Slab layouts, with `t` the tile index inside the band (row-major over tile rows and
//! columns) and `k = 4 i + j` the position in the 4x4 domain:
//! - weights `[16][Cout][Cin]`, input `[16][Cin][T]`, products `[16][Cout][T]`.

use rayon::prelude::*;

/// Output rows and columns of one tile.
pub const TILE: usize = 2;

/// `G g G^T` of every kernel of `weight` (`[Cout, Cin, 3, 3]`), as `[16][Cout][Cin]`.
pub fn transform_weights(weight: &[f32], cout: usize, cin: usize) -> Vec<f32> {
    let pairs = cout * cin;
    debug_assert_eq!(weight.len(), pairs * 9);
    let mut u = vec![0f32; 16 * pairs];
    for (pair, g) in weight.chunks_exact(9).enumerate() {
        // G g: rows g0, (g0 + g1 + g2) / 2, (g0 - g1 + g2) / 2, g2 of the kernel's rows.
        let mut gg = [[0f32; 3]; 4];
        for c in 0..3 {
            let (a, b, d) = (g[c], g[3 + c], g[6 + c]);
            gg[0][c] = a;
            gg[1][c] = 0.5 * (a + b + d);
            gg[2][c] = 0.5 * (a - b + d);
            gg[3][c] = d;
        }
        for (i, r) in gg.iter().enumerate() {
            let row = [
                r[0],
                0.5 * (r[0] + r[1] + r[2]),
                0.5 * (r[0] - r[1] + r[2]),
                r[2],
            ];
            for (j, &v) in row.iter().enumerate() {
                u[(4 * i + j) * pairs + pair] = v;
            }
        }
    }
    u
}

/// Tile rows and columns of an `h x w` output.
pub fn tiles(h: usize, w: usize) -> (usize, usize) {
    (h.div_ceil(TILE), w.div_ceil(TILE))
}

/// Every `[h, w]` plane of one sample (`cin` planes) inside a zero border: one row and column
/// before, and after enough to cover the last tile (`2 * tiles + 2` in each direction).
pub fn padded_input(x: &[f32], cin: usize, h: usize, w: usize) -> (Vec<f32>, usize, usize) {
    let (nty, ntx) = tiles(h, w);
    let (hp, wp) = (TILE * nty + 2, TILE * ntx + 2);
    let mut xp = vec![0f32; cin * hp * wp];
    xp.par_chunks_mut(hp * wp)
        .zip(x.par_chunks_exact(h * w))
        .for_each(|(dst, src)| {
            for (y, row) in src.chunks_exact(w).enumerate() {
                dst[(y + 1) * wp + 1..][..w].copy_from_slice(row);
            }
        });
    (xp, hp, wp)
}

/// `B^T d B` of every 4x4 input tile of tile rows `rows` of the padded planes `xp` (`cin`
/// planes of `hp x wp`, from [`padded_input`]), as `[16][Cin][T]` with `T = rows.len() * ntx`.
pub fn transform_input(
    xp: &[f32],
    cin: usize,
    (hp, wp): (usize, usize),
    rows: std::ops::Range<usize>,
    ntx: usize,
) -> Vec<f32> {
    let t_band = rows.len() * ntx;
    let mut v = vec![0f32; 16 * cin * t_band];
    // For each input channel, its row of T values in each of the 16 slabs.
    let mut dst: Vec<Vec<&mut [f32]>> = (0..cin).map(|_| Vec::with_capacity(16)).collect();
    for slab in v.chunks_mut((cin * t_band).max(1)) {
        for (ci, r) in slab.chunks_mut(t_band.max(1)).enumerate() {
            dst[ci].push(r);
        }
    }
    dst.into_par_iter().enumerate().for_each(|(ci, mut out)| {
        let plane = &xp[ci * hp * wp..(ci + 1) * hp * wp];
        // B^T d for a whole tile row at once (rows d0 - d2, d1 + d2, d2 - d1, d1 - d3), then
        // `. B` along each of those rows (columns 2 tx .. 2 tx + 3 of every tile).
        let mut t = vec![[0f32; 4]; wp];
        for (band_row, ty) in rows.clone().enumerate() {
            let r: [&[f32]; 4] = std::array::from_fn(|i| &plane[(TILE * ty + i) * wp..][..wp]);
            for ((((tc, &d0), &d1), &d2), &d3) in
                t.iter_mut().zip(r[0]).zip(r[1]).zip(r[2]).zip(r[3])
            {
                *tc = [d0 - d2, d1 + d2, d2 - d1, d1 - d3];
            }
            let at = band_row * ntx;
            for i in 0..4 {
                let [o0, o1, o2, o3] = &mut out[4 * i..4 * i + 4] else {
                    continue; // `out` holds all 16 slabs
                };
                let cols = t.windows(4).step_by(TILE);
                for ((((c, v0), v1), v2), v3) in cols
                    .zip(&mut o0[at..at + ntx])
                    .zip(&mut o1[at..at + ntx])
                    .zip(&mut o2[at..at + ntx])
                    .zip(&mut o3[at..at + ntx])
                {
                    let (a, b, c2, d) = (c[0][i], c[1][i], c[2][i], c[3][i]);
                    *v0 = a - c2;
                    *v1 = b + c2;
                    *v2 = c2 - b;
                    *v3 = b - d;
                }
            }
        }
    });
    v
}

/// `A^T m A` of the products `m` (`[16][Cout][T]` for tile rows `rows`), plus the bias,
/// written into `out` (`cout` planes of `h x w`, one sample).
pub fn transform_output(
    m: &[f32],
    cout: usize,
    rows: std::ops::Range<usize>,
    ntx: usize,
    (h, w): (usize, usize),
    bias: &[f32],
    out: &mut [f32],
) {
    let t_band = rows.len() * ntx;
    let slab = cout * t_band;
    out.par_chunks_mut(h * w)
        .zip(bias)
        .enumerate()
        .for_each(|(co, (plane, &b))| {
            let mk: [&[f32]; 16] = std::array::from_fn(|k| &m[k * slab + co * t_band..][..t_band]);
            // A^T m per tile column (rows m0 + m1 + m2 and m1 - m2 - m3), then `. A` along
            // each of the two rows.
            let mut s0 = vec![[0f32; 4]; ntx];
            let mut s1 = vec![[0f32; 4]; ntx];
            for (band_row, ty) in rows.clone().enumerate() {
                let at = band_row * ntx;
                for j in 0..4 {
                    let col = |i: usize| &mk[4 * i + j][at..at + ntx];
                    for (((a, b), ((&m0, &m1), &m2)), &m3) in s0
                        .iter_mut()
                        .zip(s1.iter_mut())
                        .zip(col(0).iter().zip(col(1)).zip(col(2)))
                        .zip(col(3))
                    {
                        a[j] = m0 + m1 + m2;
                        b[j] = m1 - m2 - m3;
                    }
                }
                let y0 = TILE * ty;
                for (dy, sd) in [&s0, &s1].into_iter().enumerate() {
                    if y0 + dy >= h {
                        break;
                    }
                    let row = &mut plane[(y0 + dy) * w..][..w];
                    let mut pairs = row.chunks_exact_mut(TILE);
                    for (pair, v) in (&mut pairs).zip(sd.iter()) {
                        pair[0] = v[0] + v[1] + v[2] + b;
                        pair[1] = v[1] - v[2] - v[3] + b;
                    }
                    // An odd width: the last tile's first column only.
                    if let (Some(last), Some(v)) =
                        (pairs.into_remainder().first_mut(), sd.get(w / TILE))
                    {
                        *last = v[0] + v[1] + v[2] + b;
                    }
                }
            }
        });
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::{conv2d, ConvShape};
    use crate::test_util::pattern;

    /// The three transforms around a plain (scalar) product of the slabs.
    fn winograd(x: &[f32], weight: &[f32], bias: &[f32], s: ConvShape, band: usize) -> Vec<f32> {
        let (h, w) = (s.height, s.width);
        let (nty, ntx) = tiles(h, w);
        let u = transform_weights(weight, s.cout, s.cin);
        let mut out = vec![0f32; s.batch * s.cout * h * w];
        for b in 0..s.batch {
            let (xp, hp, wp) = padded_input(&x[b * s.cin * h * w..][..s.cin * h * w], s.cin, h, w);
            let mut ty = 0;
            while ty < nty {
                let rows = ty..(ty + band).min(nty);
                let t_band = rows.len() * ntx;
                let v = transform_input(&xp, s.cin, (hp, wp), rows.clone(), ntx);
                let mut m = vec![0f32; 16 * s.cout * t_band];
                for k in 0..16 {
                    for co in 0..s.cout {
                        for ci in 0..s.cin {
                            let a = u[(k * s.cout + co) * s.cin + ci];
                            for t in 0..t_band {
                                m[(k * s.cout + co) * t_band + t] +=
                                    a * v[(k * s.cin + ci) * t_band + t];
                            }
                        }
                    }
                }
                let plane = s.cout * h * w;
                transform_output(
                    &m,
                    s.cout,
                    rows.clone(),
                    ntx,
                    (h, w),
                    bias,
                    &mut out[b * plane..][..plane],
                );
                ty = rows.end;
            }
        }
        out
    }

    #[test]
    fn winograd_tiles_sum_like_the_direct_convolution() {
        // Odd and even sizes (a last tile half outside the frame), one and several bands,
        // two samples.
        for (cin, cout, h, w, band) in [(3, 5, 7, 9, 1), (4, 2, 8, 6, 2), (6, 7, 5, 12, 10)] {
            let s = ConvShape {
                batch: 2,
                cin,
                cout,
                height: h,
                width: w,
                kernel: 3,
                stride: 1,
                padding: 1,
            };
            let x = pattern(2 * cin * h * w, 3);
            let weight = pattern(cout * cin * 9, 5);
            let bias = pattern(cout, 7);
            let want = conv2d(&x, &weight, Some(&bias), s);
            let got = winograd(&x, &weight, &bias, s, band);
            let err = got
                .iter()
                .zip(&want)
                .map(|(a, b)| (a - b).abs())
                .fold(0f32, f32::max);
            assert!(err < 1e-5, "{cin}->{cout} {h}x{w} band {band}: {err}");
        }
    }
}
