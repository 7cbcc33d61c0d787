//! CPU inference kernels for the layers candle 0.11 handles slowly.
//!
//! candle's CPU convolution is im2col + gemm with a single-threaded layout copy, slow at 8-32
//! channels and full image resolution, and its GroupNorm makes five passes over memory. The
//! embedded model's VAE spends almost all its time in exactly those layers, so they get direct
//! kernels here; with AVX2 register tiles (picked at run time) the direct convolution also
//! beats im2col + gemm on the UNet's layers and on SD2's full-resolution ones, on a CPU
//! without AVX-512 (with it, gemm's AVX-512 kernels take those layers). They are
//! forward-only: [`crate::layers`] uses them when no gradient is being recorded and falls
//! back to candle's differentiable ops otherwise.

use multiversion::multiversion;
use multiversion::target::selected_target;
#[cfg(target_arch = "x86_64")]
use pulp::{
    f32x8,
    x86::{V3, V4},
};
use rayon::prelude::*;

/// Geometry of a square-kernel 2-D convolution.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvShape {
    pub batch: usize,
    pub cin: usize,
    pub cout: usize,
    pub height: usize,
    pub width: usize,
    pub kernel: usize,
    pub stride: usize,
    pub padding: usize,
}

impl ConvShape {
    pub fn out_size(&self) -> (usize, usize) {
        let o = |n: usize| (n + 2 * self.padding - self.kernel) / self.stride + 1;
        (o(self.height), o(self.width))
    }
}

/// Output channels computed together: each input value loaded is used this many times.
const CO_BLOCK: usize = 4;
/// Output columns per register tile (two AVX2 registers per channel): each broadcast weight
/// serves this many columns. 16 against 8 made the autoencoder's 3- to 16-channel layers
/// 1.3-1.7x faster (docs/measurements.md).
const X_BLOCK: usize = 16;
/// Output rows per parallel task.
const ROW_BLOCK: usize = 8;

/// Every [H, W] plane of `x` ([B, Cin, H, W]) inside a zero border of `s.padding` rows top
/// and bottom and `s.padding` columns left, widened with zeros to `wp` columns, so the kernels'
/// inner loops read without bounds branches.
fn zero_padded(x: &[f32], s: ConvShape, wp: usize) -> Vec<f32> {
    let (p, hp) = (s.padding, s.height + 2 * s.padding);
    // Written once, in order: zeroing the whole buffer first cost as much as the copy.
    let mut xp = Vec::with_capacity(s.batch * s.cin * hp * wp);
    let zeros = |xp: &mut Vec<f32>, n: usize| xp.resize(xp.len() + n, 0.0);
    for src in x.chunks_exact(s.height * s.width) {
        zeros(&mut xp, p * wp);
        for row in src.chunks_exact(s.width) {
            zeros(&mut xp, p);
            xp.extend_from_slice(row);
            zeros(&mut xp, wp - p - s.width);
        }
        zeros(&mut xp, p * wp);
    }
    xp
}

/// Where a row of `wp` values split by [`split_phases`] holds its odd columns.
fn odd_columns_start(wp: usize) -> usize {
    wp.div_ceil(2)
}

/// Rewrites every row of `wp` values of `xp` as its even columns followed by its odd ones,
/// so that a stride-2 tile loads each tap's inputs as one contiguous run.
fn split_phases(xp: &mut [f32], wp: usize) {
    let half = odd_columns_start(wp);
    xp.par_chunks_mut(wp * 64).for_each(|rows| {
        let mut tmp = vec![0f32; wp];
        for row in rows.chunks_exact_mut(wp) {
            for (i, &v) in row.iter().enumerate() {
                tmp[(i % 2) * half + i / 2] = v;
            }
            row.copy_from_slice(&tmp);
        }
    });
}

/// Direct convolution. `x` is [B, Cin, H, W], `weight` [Cout, Cin, k, k], output
/// [B, Cout, Ho, Wo].
///
/// The input is copied once into zero-padded planes so the inner loop has no bounds
/// branches; a tile of output channels x columns ([`simd_tile`] where the CPU has AVX2,
/// else `CO_BLOCK` x `X_BLOCK`) stays in registers while it accumulates over every input
/// channel and kernel tap. Tasks are (sample, channel block, row block); each writes its
/// rows of the output in place.
pub fn conv2d(x: &[f32], weight: &[f32], bias: Option<&[f32]>, s: ConvShape) -> Vec<f32> {
    conv2d_in(x, weight, bias, s, simd_tile(s))
}

/// [`conv2d`] in the given register tile (`None`: the portable one).
fn conv2d_in(
    x: &[f32],
    weight: &[f32],
    bias: Option<&[f32]>,
    s: ConvShape,
    tile: Option<SimdTile>,
) -> Vec<f32> {
    let (ho, wo) = s.out_size();
    let (k, st) = (s.kernel, s.stride);
    let hp = s.height + 2 * s.padding;
    let (co_block, x_block) = tile.map_or((CO_BLOCK, X_BLOCK), |t| (t.channels, t.columns()));
    // Wide enough that a full tile past the last column still reads inside the buffer.
    let wo_tiles = wo.div_ceil(x_block) * x_block;
    let wp = (s.width + 2 * s.padding).max((wo_tiles - 1) * st + k);
    let mut xp = zero_padded(x, s, wp);
    // The AVX2 tiles at stride 2 read each padded row as its even columns, then its odd ones.
    if tile.is_some() && st == 2 {
        split_phases(&mut xp, wp);
    }
    // Weights as [co_block][ci][ky][kx][co_block], zero for channels past Cout.
    let blocks = s.cout.div_ceil(co_block);
    let kk = k * k;
    let mut wb = vec![0f32; blocks * s.cin * kk * co_block];
    for co in 0..s.cout {
        for ci in 0..s.cin {
            for t in 0..kk {
                let (blk, lane) = (co / co_block, co % co_block);
                wb[((blk * s.cin + ci) * kk + t) * co_block + lane] =
                    weight[(co * s.cin + ci) * kk + t];
            }
        }
    }
    let row_blocks = ho.div_ceil(ROW_BLOCK);
    let plane_out = ho * wo;
    let mut out = vec![0f32; s.batch * s.cout * plane_out];
    // Every output plane in pieces of `ROW_BLOCK` rows, indexed [b][co][rb]; a task takes the
    // pieces of its channel block and writes them in place.
    let mut pieces: Vec<Option<&mut [f32]>> = out
        .chunks_mut(plane_out.max(1))
        .flat_map(|plane| plane.chunks_mut((ROW_BLOCK * wo).max(1)))
        .map(Some)
        .collect();
    let mut tasks = Vec::with_capacity(s.batch * blocks * row_blocks);
    // Neighbouring tasks read the same input rows: the channel blocks of one row block.
    for b in 0..s.batch {
        for rb in 0..row_blocks {
            for cb in 0..blocks {
                let lanes: Vec<&mut [f32]> = (cb * co_block..((cb + 1) * co_block).min(s.cout))
                    .filter_map(|co| pieces[(b * s.cout + co) * row_blocks + rb].take())
                    .collect();
                tasks.push((b, cb, rb, lanes));
            }
        }
    }
    let plan = ConvPlan {
        s,
        tile,
        ci_chunk: tile.map_or(s.cin, |_| input_channel_chunk(s, wp)).max(1),
        xp: &xp,
        wb: &wb,
        bias,
        ho,
        wo,
        hp,
        wp,
    };
    tasks
        .into_par_iter()
        .for_each(|(b, cb, rb, mut lanes)| conv_tile(&plan, b, cb, rb, &mut lanes));
    out
}

/// What every output tile of one convolution reads.
struct ConvPlan<'a> {
    s: ConvShape,
    /// The AVX2 tile, if one runs this convolution; else the portable [`CO_BLOCK`] x
    /// [`X_BLOCK`] one.
    tile: Option<SimdTile>,
    /// Input channels an AVX2 tile sums before it moves on to the next output row.
    ci_chunk: usize,
    /// The zero-padded input.
    xp: &'a [f32],
    /// The weights as `[co_block][ci][ky][kx][co_block]`, `co_block` the tile's channels.
    wb: &'a [f32],
    bias: Option<&'a [f32]>,
    ho: usize,
    wo: usize,
    hp: usize,
    wp: usize,
}

impl ConvPlan<'_> {
    /// The bias of channel block `cb` of `N` channels, zero past Cout (and without a bias).
    fn block_bias<const N: usize>(&self, cb: usize) -> [f32; N] {
        std::array::from_fn(|lane| {
            let co = cb * N + lane;
            match self.bias {
                Some(b) if co < self.s.cout => b[co],
                _ => 0.0,
            }
        })
    }
}

/// One parallel task of [`conv2d`]: `CO_BLOCK` output channels of `ROW_BLOCK` rows of sample
/// `b`, written into `lanes` (those rows of each channel below Cout). Compiled for AVX-512
/// and AVX2 as well as the baseline and picked at run time. The sums keep their order in
/// every version; the AVX versions fuse each multiply-add (one rounding instead of two).
#[multiversion(targets("x86_64+avx512f+avx512bw+avx512dq+avx512vl+fma", "x86_64+avx2+fma"))]
fn conv_tile<'a>(p: &ConvPlan<'a>, b: usize, cb: usize, rb: usize, lanes: &mut [&mut [f32]]) {
    #[cfg(target_arch = "x86_64")]
    if let (Some(tile), Some(simd)) = (p.tile, V3::try_new()) {
        // The channels this block really has: a last block of 1-4 runs a smaller tile.
        let used = lanes.len();
        return match (tile == WIDE_TILE, p.s.kernel, p.s.stride, used) {
            (true, 1, _, ..=2) => {
                simd.vectorize(|| conv_tile_v3::<6, 2, 2, 1, 1>(simd, p, b, cb, rb, lanes))
            }
            (true, 1, _, ..=4) => {
                simd.vectorize(|| conv_tile_v3::<6, 4, 2, 1, 1>(simd, p, b, cb, rb, lanes))
            }
            (true, 1, _, _) => {
                simd.vectorize(|| conv_tile_v3::<6, 6, 2, 1, 1>(simd, p, b, cb, rb, lanes))
            }
            (true, _, 1, ..=2) => {
                simd.vectorize(|| conv_tile_v3::<6, 2, 2, 3, 1>(simd, p, b, cb, rb, lanes))
            }
            (true, _, 1, ..=4) => {
                simd.vectorize(|| conv_tile_v3::<6, 4, 2, 3, 1>(simd, p, b, cb, rb, lanes))
            }
            (true, _, 1, _) => {
                simd.vectorize(|| conv_tile_v3::<6, 6, 2, 3, 1>(simd, p, b, cb, rb, lanes))
            }
            (true, _, _, ..=2) => {
                simd.vectorize(|| conv_tile_v3::<6, 2, 2, 3, 2>(simd, p, b, cb, rb, lanes))
            }
            (true, _, _, ..=4) => {
                simd.vectorize(|| conv_tile_v3::<6, 4, 2, 3, 2>(simd, p, b, cb, rb, lanes))
            }
            (true, _, _, _) => {
                simd.vectorize(|| conv_tile_v3::<6, 6, 2, 3, 2>(simd, p, b, cb, rb, lanes))
            }
            (false, _, _, ..=2) => {
                simd.vectorize(|| conv_tile_v3::<4, 2, 2, 3, 1>(simd, p, b, cb, rb, lanes))
            }
            (false, _, _, _) => {
                simd.vectorize(|| conv_tile_v3::<4, 4, 2, 3, 1>(simd, p, b, cb, rb, lanes))
            }
        };
    }
    if selected_target!().supports_feature_str("fma") {
        conv_tile_with::<true>(p, b, cb, rb, lanes)
    } else {
        conv_tile_with::<false>(p, b, cb, rb, lanes)
    }
}

#[inline(always)]
fn conv_tile_with<const FUSED: bool>(
    p: &ConvPlan,
    b: usize,
    cb: usize,
    rb: usize,
    lanes: &mut [&mut [f32]],
) {
    let (s, xp, wb) = (p.s, p.xp, p.wb);
    let (ho, wo, hp, wp) = (p.ho, p.wo, p.hp, p.wp);
    let (k, st) = (s.kernel, s.stride);
    let kk = k * k;
    let (y0, y1) = (rb * ROW_BLOCK, ((rb + 1) * ROW_BLOCK).min(ho));
    let w_blk = &wb[cb * s.cin * kk * CO_BLOCK..(cb + 1) * s.cin * kk * CO_BLOCK];
    debug_assert!(p.tile.is_none());
    let init: [f32; CO_BLOCK] = p.block_bias(cb);
    let x_b = &xp[b * s.cin * hp * wp..(b + 1) * s.cin * hp * wp];
    for oy in y0..y1 {
        for x0 in (0..wo).step_by(X_BLOCK) {
            let mut acc = [[0f32; X_BLOCK]; CO_BLOCK];
            for (lane, a) in acc.iter_mut().enumerate() {
                *a = [init[lane]; X_BLOCK];
            }
            for ci in 0..s.cin {
                let plane = &x_b[ci * hp * wp..(ci + 1) * hp * wp];
                for ky in 0..k {
                    let row = &plane[(oy * st + ky) * wp..(oy * st + ky + 1) * wp];
                    for kx in 0..k {
                        let wv = &w_blk[((ci * kk) + ky * k + kx) * CO_BLOCK..][..CO_BLOCK];
                        let mut xv = [0f32; X_BLOCK];
                        if st == 1 {
                            xv.copy_from_slice(&row[x0 + kx..x0 + kx + X_BLOCK]);
                        } else {
                            for (l, v) in xv.iter_mut().enumerate() {
                                *v = row[(x0 + l) * st + kx];
                            }
                        }
                        for (a, &w) in acc.iter_mut().zip(wv) {
                            for (al, &xl) in a.iter_mut().zip(&xv) {
                                *al = mul_add::<FUSED>(w, xl, *al);
                            }
                        }
                    }
                }
            }
            let n = X_BLOCK.min(wo - x0);
            let at = (oy - y0) * wo + x0;
            for (dst, a) in lanes.iter_mut().zip(&acc) {
                dst[at..at + n].copy_from_slice(&a[..n]);
            }
        }
    }
}

/// A register tile of the AVX2 kernel: `channels` output channels x `vectors` 8-lane
/// vectors of output columns, one accumulator register each (AVX2 has 16 registers).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct SimdTile {
    channels: usize,
    vectors: usize,
}

impl SimdTile {
    fn columns(self) -> usize {
        8 * self.vectors
    }
}

/// Layers with more than 8 output channels: each tap loads 2 input vectors and 6 weights
/// for 12 multiply-adds (the portable 4 x 16 tile does 8 for 6 loads).
const WIDE_TILE: SimdTile = SimdTile {
    channels: 6,
    vectors: 2,
};
/// Layers with at most 8 (the autoencoder's 3 to 8 at full resolution): 4 channels x 16
/// columns, 8 accumulators. 4 x 24 (12 accumulators, 3 input vectors, a broadcast: all 16
/// registers) spilled and ran at half the speed.
const NARROW_TILE: SimdTile = SimdTile {
    channels: 4,
    vectors: 2,
};

/// Bytes that one chunk of input channels ([`input_channel_chunk`]) of an AVX2 tile reads
/// for one output row, at most: K padded input rows of each channel of the chunk and their
/// weights, to stay in a 512 KiB L2 cache from one output row to the next.
const TILE_CHUNK_BYTES: usize = 256 << 10;
/// Input channels per chunk at most, so that one register tile's weights (6 x 9 per
/// channel) and input rows (two cache lines each) come close to fitting a 32 KiB L1 cache:
/// 512 channels at 80 columns ran 1.3x faster in chunks of 64 than in the L2's chunks of
/// 200 (docs/measurements.md).
const TILE_CHUNK_CHANNELS: usize = 64;

/// How many input channels an AVX2 tile of `s` sums per pass over its output rows, on
/// padded rows of `wp` values.
fn input_channel_chunk(s: ConvShape, wp: usize) -> usize {
    channels_in_cache(s, wp).clamp(1, TILE_CHUNK_CHANNELS.min(s.cin.max(1)))
}

/// How many input channels' K padded rows of `wp` values (and their weights for one
/// channel block) fit [`TILE_CHUNK_BYTES`].
fn channels_in_cache(s: ConvShape, wp: usize) -> usize {
    let per_channel = (s.kernel * wp + s.kernel * s.kernel * WIDE_TILE.channels) * 4;
    TILE_CHUNK_BYTES / per_channel.max(1)
}

/// Output columns from which the wide tile runs a layer whose input rows of all channels do
/// not fit [`TILE_CHUNK_BYTES`] (it then sums them in chunks): SD2's autoencoder at full
/// resolution, where it ran 1.1-1.5x faster than im2col + gemm. On narrower planes of many
/// channels it reads a channel block's weights again for every few columns, and im2col +
/// gemm, which blocks for the caches, was faster: 1.1x at 512 channels x 80 columns, 2x at
/// 640 x 20, 4x at 1280 x 10 (docs/measurements.md).
const WIDE_TILE_MIN_CHUNKED_COLUMNS: usize = 256;

/// The AVX2 tile [`conv2d`] runs `s` in, if any: [`avx2_tile`], except that on a CPU with
/// AVX-512 the wide tile keeps only layers of at most [`WIDE_TILE_MAX_CHANNELS_AVX512`]
/// channels whose input rows all fit the cache; the others go to im2col + gemm.
fn simd_tile(s: ConvShape) -> Option<SimdTile> {
    let tile = avx2_tile(s);
    if tile == Some(WIDE_TILE) && has_avx512() {
        let wp = s.width.div_ceil(8) * 8 + 2;
        let fits = channels_in_cache(s, wp) >= s.cin;
        if !fits || s.cin.max(s.cout) > WIDE_TILE_MAX_CHANNELS_AVX512 {
            return None;
        }
    }
    tile
}

/// The most channels of a layer the wide AVX2 tile runs on a CPU with AVX-512. gemm's
/// AVX-512 kernels were faster than the tile on every SD2-size layer (the autoencoder's
/// 128 and 256 channels at full resolution, the UNet's 320 and more), and the tile was
/// level with them or faster on the embedded model's layers of 16 to 128 channels
/// (docs/measurements.md).
const WIDE_TILE_MAX_CHANNELS_AVX512: usize = 128;

/// The AVX2 tile that runs `s` where the CPU has AVX2 + FMA: the narrow tile for 3x3
/// kernels at stride 1 up to 8 output channels; the wide one above, for 3x3 kernels at
/// stride 1 or 2 and unpadded 1x1 ones, where every input channel's rows fit the cache or
/// the rows are long ([`WIDE_TILE_MIN_CHUNKED_COLUMNS`]).
fn avx2_tile(s: ConvShape) -> Option<SimdTile> {
    let wp = s.width.div_ceil(8) * 8 + 2;
    let fits = channels_in_cache(s, wp) >= s.cin;
    #[cfg(target_arch = "x86_64")]
    if V3::try_new().is_some() {
        let three = s.kernel == 3 && s.stride <= 2;
        let pointwise = s.kernel == 1 && s.stride == 1 && s.padding == 0;
        // At stride 2 the rows' split into phases cost the narrow tile what it saved.
        if s.cout <= 8 {
            return (s.kernel == 3 && s.stride == 1).then_some(NARROW_TILE);
        }
        let (_, wo) = s.out_size();
        if (three || pointwise) && (fits || wo >= WIDE_TILE_MIN_CHUNKED_COLUMNS) {
            return Some(WIDE_TILE);
        }
    }
    let _ = fits;
    None
}

/// Whether the CPU has AVX-512 (whose gemm kernels take the wide layers, [`simd_tile`]).
pub fn has_avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    return V4::try_new().is_some();
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// Whether [`conv2d`] runs `s` in the wide AVX2 tile ([`simd_tile`]), which makes the direct
/// kernel faster than im2col + gemm for layers of many channels.
pub fn has_wide_tile(s: ConvShape) -> bool {
    simd_tile(s) == Some(WIDE_TILE)
}

/// [`conv_tile_with`] in AVX2 registers: blocks of `CO` channels (the weights' layout), of
/// which this task's block holds `CU` or fewer (a last block of 1-4 channels runs with
/// `CU` = 2 or 4 instead of computing zeros), x `XV` vectors of columns, a `K` x `K` kernel
/// (3, or 1 at stride 1) at stride `STRIDE` (1 or 2). The taps of one input row are unrolled
/// (a loop of three kept the accumulators in memory between rows). The input channels run
/// in chunks of [`ConvPlan::ci_chunk`], all rows of the task per chunk, the partial sums
/// kept in the output: the three input rows of a chunk stay in the L2 cache from one output
/// row to the next, which those of every channel of an SD2-size layer do not.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn conv_tile_v3<
    const CO: usize,
    const CU: usize,
    const XV: usize,
    const K: usize,
    const STRIDE: usize,
>(
    simd: V3,
    p: &ConvPlan,
    b: usize,
    cb: usize,
    rb: usize,
    lanes: &mut [&mut [f32]],
) {
    let xb = 8 * XV;
    let (s, wo) = (p.s, p.wo);
    let (y0, y1) = (rb * ROW_BLOCK, ((rb + 1) * ROW_BLOCK).min(p.ho));
    let bias: [f32; CO] = p.block_bias(cb);
    for ci0 in (0..s.cin).step_by(p.ci_chunk) {
        let chunk = ci0..(ci0 + p.ci_chunk).min(s.cin);
        for oy in y0..y1 {
            let at = (oy - y0) * wo;
            for x0 in (0..wo).step_by(xb) {
                let t = TileAt {
                    ci: chunk.clone(),
                    b,
                    cb,
                    oy,
                    x0,
                    at: at + x0,
                };
                // A last piece of a row of at most 8 columns takes one vector, not two.
                if XV == 2 && wo - x0 <= 8 {
                    tile_v3::<CO, CU, 1, K, STRIDE>(simd, p, &t, &bias, lanes);
                } else {
                    tile_v3::<CO, CU, XV, K, STRIDE>(simd, p, &t, &bias, lanes);
                }
            }
        }
    }
}

/// Where one register tile of [`conv_tile_v3`] lies: input channels `ci` of sample `b`,
/// channel block `cb`, output row `oy` from column `x0`, written at `at` in each lane.
#[cfg(target_arch = "x86_64")]
struct TileAt {
    ci: std::ops::Range<usize>,
    b: usize,
    cb: usize,
    oy: usize,
    x0: usize,
    at: usize,
}

/// One register tile of [`conv_tile_v3`]: starts from the bias (first chunk of input
/// channels) or from the partial sums in `lanes`, and stores its sums back.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn tile_v3<
    const CO: usize,
    const CU: usize,
    const XV: usize,
    const K: usize,
    const STRIDE: usize,
>(
    simd: V3,
    p: &ConvPlan,
    t: &TileAt,
    bias: &[f32; CO],
    lanes: &mut [&mut [f32]],
) {
    let xb = 8 * XV;
    let (s, hp, wp) = (p.s, p.hp, p.wp);
    let n = xb.min(p.wo - t.x0);
    let mut acc = [[simd.splat_f32x8(0.0); XV]; CU];
    if t.ci.start == 0 {
        for (a, &v) in acc.iter_mut().zip(bias) {
            *a = [simd.splat_f32x8(v); XV];
        }
    } else {
        for (a, src) in acc.iter_mut().zip(lanes.iter()) {
            let mut tile = [[0f32; 8]; XV];
            tile.as_flattened_mut()[..n].copy_from_slice(&src[t.at..t.at + n]);
            *a = std::array::from_fn(|v| pulp::cast(tile[v]));
        }
    }
    let x_b = &p.xp[t.b * s.cin * hp * wp..(t.b + 1) * s.cin * hp * wp];
    let w_blk = &p.wb[t.cb * s.cin * K * K * CO..(t.cb + 1) * s.cin * K * K * CO];
    let (oy, x0) = (t.oy, t.x0);
    // One input row (ci, ky) and its K taps' weights at a time. Plain index loops: an
    // iterator chain here was left as a call, across which the accumulators were spilled.
    for ci in t.ci.clone() {
        for ky in 0..K {
            let at = (ci * hp + oy * STRIDE + ky) * wp;
            let w = &w_blk[(ci * K + ky) * K * CO..(ci * K + ky + 1) * K * CO];
            // At stride 1 the taps read the row at x0, x0 + 1, x0 + 2; at stride 2 the row
            // holds its even columns, then its odd ones ([`split_phases`]): the taps read
            // the even half at x0 and x0 + 1, the odd half at x0.
            let main = &x_b[at + x0..at + x0 + K - 1 + xb];
            let odd = if STRIDE == 1 {
                main
            } else {
                let odd = at + odd_columns_start(wp) + x0;
                &x_b[odd..odd + xb]
            };
            for kx in 0..K {
                let piece = match (STRIDE, kx) {
                    (1, _) => &main[kx..kx + xb],
                    (_, 1) => &odd[..xb],
                    _ => &main[kx / 2..kx / 2 + xb],
                };
                let (xs, _) = piece.as_chunks::<8>();
                let xv: [f32x8; XV] = std::array::from_fn(|v| pulp::cast(xs[v]));
                for (a, &wv) in acc.iter_mut().zip(&w[kx * CO..kx * CO + CU]) {
                    let wv = simd.splat_f32x8(wv);
                    for (a, &x) in a.iter_mut().zip(&xv) {
                        *a = simd.mul_add_f32x8(wv, x, *a);
                    }
                }
            }
        }
    }
    for (dst, a) in lanes.iter_mut().zip(&acc) {
        let mut tile = [[0f32; 8]; XV];
        for (t, &v) in tile.iter_mut().zip(a) {
            *t = pulp::cast(v);
        }
        dst[t.at..t.at + n].copy_from_slice(&tile.as_flattened()[..n]);
    }
}

/// a * b + c, as one fused instruction where `FUSED` (set by a multiversioned kernel whose
/// target has FMA); without FMA `mul_add` would be a libm call.
#[inline(always)]
pub(crate) fn mul_add<const FUSED: bool>(a: f32, b: f32, c: f32) -> f32 {
    if FUSED {
        a.mul_add(b, c)
    } else {
        a * b + c
    }
}

/// im2col of a square-kernel convolution: `[B, Cin * k * k (+ 1), Ho * Wo]` (row `(ci, ky,
/// kx)`, column `(oy, ox)`), so each sample's convolution is one gemm
/// `[Cout, Cin*k*k (+1)] x cols[b]` that writes `[Cout, Ho*Wo]` in place: no transpose of the
/// output afterwards. With `ones_row` a last row of ones lets the gemm add the bias (the
/// weight's last column), which saves a broadcast add and its thread barrier per layer. Each
/// row is built from whole row copies of zero-padded planes (candle's im2col moves one
/// element at a time with bounds checks).
pub fn im2col(x: &[f32], s: ConvShape, ones_row: bool) -> Vec<f32> {
    let (ho, wo) = s.out_size();
    let xp = padded_planes(x, s);
    let per_sample = (s.cin * s.kernel * s.kernel + usize::from(ones_row)) * ho * wo;
    let mut cols = vec![0f32; s.batch * per_sample];
    for (b, out) in cols.chunks_exact_mut(per_sample).enumerate() {
        fill_columns(out, &xp, s, b, 0..ho);
    }
    cols
}

/// Every plane of `x` inside its zero border, as [`im2col_band`] reads them.
pub fn padded_planes(x: &[f32], s: ConvShape) -> Vec<f32> {
    zero_padded(x, s, s.width + 2 * s.padding)
}

/// The im2col columns of output rows `rows` of sample `sample` alone, `[Cin * k * k,
/// rows.len() * Wo]`, from the planes of [`padded_planes`]: a wide layer at full resolution
/// convolves band by band, so its columns never exist whole (128 channels at 640x480 would
/// be 1.4 GB).
pub fn im2col_band(
    xp: &[f32],
    s: ConvShape,
    sample: usize,
    rows: std::ops::Range<usize>,
) -> Vec<f32> {
    let (_, wo) = s.out_size();
    let mut cols = vec![0f32; s.cin * s.kernel * s.kernel * rows.len() * wo];
    fill_columns(&mut cols, xp, s, sample, rows);
    cols
}

/// Fills `out`, `[Cin * k * k (+ 1), rows.len() * Wo]`, with the columns of output rows
/// `rows` of sample `b`, reading the zero-padded planes `xp`; a row past the taps is ones.
fn fill_columns(out: &mut [f32], xp: &[f32], s: ConvShape, b: usize, rows: std::ops::Range<usize>) {
    let (_, wo) = s.out_size();
    let (k, st, p) = (s.kernel, s.stride, s.padding);
    let (hp, wp) = (s.height + 2 * p, s.width + 2 * p);
    let taps = s.cin * k * k;
    let n = rows.len() * wo;
    out.par_chunks_mut(n).enumerate().for_each(|(r, out)| {
        if r == taps {
            out.fill(1.0);
            return;
        }
        let (ci, ky, kx) = (r / (k * k), (r / k) % k, r % k);
        let plane = &xp[(b * s.cin + ci) * hp * wp..][..hp * wp];
        for (oy, o) in rows.clone().zip(out.chunks_exact_mut(wo)) {
            let line = &plane[(oy * st + ky) * wp + kx..];
            if st == 1 {
                o.copy_from_slice(&line[..wo]);
            } else {
                for (ox, v) in o.iter_mut().enumerate() {
                    *v = line[ox * st];
                }
            }
        }
    });
}

/// Nearest-neighbour upsampling by exactly 2 of `planes` planes of `[h, w]` (F.interpolate's
/// nearest mode at twice the size: output (y, x) reads input (y / 2, x / 2)). Each doubled
/// row is built once and written twice; candle's version computes a source index per
/// output value in one thread.
pub fn upsample_nearest_2x(x: &[f32], planes: usize, h: usize, w: usize) -> Vec<f32> {
    let mut out = vec![0f32; planes * 4 * h * w];
    if w == 0 {
        return out;
    }
    out.par_chunks_mut(4 * w)
        .zip(x.par_chunks(w))
        .for_each(|(rows, src)| {
            let (first, second) = rows.split_at_mut(2 * w);
            for (pair, &v) in first.chunks_exact_mut(2).zip(src) {
                pair.fill(v);
            }
            second.copy_from_slice(first);
        });
    out
}

/// diffusers' GEGLU over rows of `2 * half` values (`half` >= 1, `h.len()` a multiple of
/// `2 * half`): `row[..half] * gelu(row[half..])`, the exact (erf) GELU.
pub fn geglu(h: &[f32], half: usize) -> Vec<f32> {
    let mut out = vec![0f32; h.len() / 2];
    out.par_chunks_mut(half.max(1) * 64)
        .zip(h.par_chunks(2 * half.max(1) * 64))
        .for_each(|(o, x)| {
            for (orow, xrow) in o.chunks_exact_mut(half).zip(x.chunks_exact(2 * half)) {
                let (hidden, gate) = xrow.split_at(half);
                let done = geglu_simd(orow, hidden, gate);
                for ((y, &a), &g) in orow[done..]
                    .iter_mut()
                    .zip(&hidden[done..])
                    .zip(&gate[done..])
                {
                    *y = a * 0.5 * g * (1.0 + erf(g * std::f32::consts::FRAC_1_SQRT_2));
                }
            }
        });
    out
}

/// The whole 8-lane vectors of one GEGLU row in AVX2 registers, where the CPU has them;
/// returns how many values it wrote (the rest are the caller's).
fn geglu_simd(o: &mut [f32], hidden: &[f32], gate: &[f32]) -> usize {
    #[cfg(target_arch = "x86_64")]
    if let Some(simd) = V3::try_new() {
        return simd.vectorize(|| {
            let (o8, _) = o.as_chunks_mut::<8>();
            let (a8, _) = hidden.as_chunks::<8>();
            let (g8, _) = gate.as_chunks::<8>();
            let c = |v: f32| simd.splat_f32x8(v);
            for ((y, &a), &g) in o8.iter_mut().zip(a8).zip(g8) {
                let (a, g): (f32x8, f32x8) = (pulp::cast(a), pulp::cast(g));
                let e = erf_f32x8(simd, simd.mul_f32x8(g, c(std::f32::consts::FRAC_1_SQRT_2)));
                let gelu = simd.mul_f32x8(simd.mul_f32x8(g, c(0.5)), simd.add_f32x8(c(1.0), e));
                *y = pulp::cast(simd.mul_f32x8(a, gelu));
            }
            o8.len() * 8
        });
    }
    let _ = (o, hidden, gate);
    0
}

/// [`erf`] of eight lanes in AVX2 registers.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn erf_f32x8(simd: V3, x: f32x8) -> f32x8 {
    let c = |v: f32| simd.splat_f32x8(v);
    let sign: f32x8 = pulp::cast(simd.splat_u32x8(0x8000_0000));
    let a = simd.and_f32x8(x, pulp::cast(simd.splat_u32x8(0x7fff_ffff)));
    let t = simd.div_f32x8(c(1.0), simd.mul_add_f32x8(c(0.327_591_1), a, c(1.0)));
    let mut poly = c(1.061_405_4);
    for k in [-1.453_152_1, 1.421_413_8, -0.284_496_72, 0.254_829_6] {
        poly = simd.mul_add_f32x8(poly, t, c(k));
    }
    let poly = simd.mul_f32x8(poly, t);
    let e = exp_f32x8(simd, simd.mul_f32x8(simd.sub_f32x8(c(0.0), a), a));
    // 1 - poly e >= 0: the sign of x goes straight into the sign bit.
    let y = simd.sub_f32x8(c(1.0), simd.mul_f32x8(poly, e));
    simd.or_f32x8(y, simd.and_f32x8(x, sign))
}

/// erf by Abramowitz & Stegun 7.1.26 (absolute error below 1.5e-7, f32's own resolution
/// near 1): one exp instead of libm's branchy erff.
fn erf(x: f32) -> f32 {
    let a = x.abs();
    let t = 1.0 / (1.0 + 0.327_591_1 * a);
    let poly = ((((1.061_405_4 * t - 1.453_152_1) * t + 1.421_413_8) * t - 0.284_496_72) * t
        + 0.254_829_6)
        * t;
    let y = 1.0 - poly * exp(-a * a);
    y.copysign(x)
}

/// e^x in f32 without a libm call, so loops over it vectorise: x = n ln2 + r with |r| <=
/// ln2 / 2, e^r by its degree-6 Taylor polynomial, 2^n built in the exponent bits. Relative
/// error below 4e-7 (a few ulp) against libm's expf on [-87, 88] (tested); the argument is
/// clamped there (e^-87 is about 1.6e-38, the smallest normal range), NaN stays NaN.
/// It replaces libm's expf, which SiLU (after every GroupNorm) and GELU call per element.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    const ROUND: f32 = 12_582_912.0; // 1.5 * 2^23: adding it rounds to an integer
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    let x = x.clamp(-87.0, 88.0);
    let shifted = x * std::f32::consts::LOG2_E + ROUND;
    let n = shifted - ROUND;
    let r = x - n * LN2_HI - n * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    // n as an integer from the low mantissa bits of `shifted` (there n + 2^22 sits), not by
    // `n as i32`: Rust's saturating float-to-int cast has a NaN branch that keeps the loops
    // over this function scalar.
    let n_int = shifted.to_bits().wrapping_sub(ROUND.to_bits());
    let scale = f32::from_bits(n_int.wrapping_add(127) << 23);
    p * scale
}

/// [`exp`] of eight lanes in AVX2 registers, the polynomial in fused multiply-adds (the
/// scalar function's separate products and sums, twice the instructions, were the bulk of
/// the attention kernel's softmax). Within a few ulp of [`exp`].
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub(crate) fn exp_f32x8(simd: V3, x: f32x8) -> f32x8 {
    const ROUND: f32 = 12_582_912.0;
    let c = |v: f32| simd.splat_f32x8(v);
    let x = simd.min_f32x8(simd.max_f32x8(x, c(-87.0)), c(88.0));
    let shifted = simd.mul_add_f32x8(x, c(std::f32::consts::LOG2_E), c(ROUND));
    let n = simd.sub_f32x8(shifted, c(ROUND));
    let r = simd.mul_add_f32x8(n, c(-0.693_145_75), x);
    let r = simd.mul_add_f32x8(n, c(-1.428_606_8e-6), r);
    let mut p = c(1.0 / 720.0);
    for coefficient in [1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0] {
        p = simd.mul_add_f32x8(p, r, c(coefficient));
    }
    let n_int = simd.wrapping_sub_u32x8(pulp::cast(shifted), simd.splat_u32x8(ROUND.to_bits()));
    let scale = simd.shl_const_u32x8::<23>(simd.wrapping_add_u32x8(n_int, simd.splat_u32x8(127)));
    simd.mul_f32x8(p, pulp::cast(scale))
}

/// Softmax of `scale * row` over every row of `row_len` values of `x`: one pass for the
/// maximum, one for the exponentials and their sum, one to normalise, per parallel task.
/// candle's softmax calls libm's expf per element, and the attention scale is a separate op
/// in front of it.
/// `row_len` must be positive and divide `x.len()`.
pub fn softmax_rows(x: &[f32], row_len: usize, scale: f32) -> Vec<f32> {
    debug_assert!(row_len > 0 && x.len().is_multiple_of(row_len));
    let mut out = vec![0f32; x.len()];
    let rows_per_task = (4096 / row_len.max(1)).max(1);
    out.par_chunks_mut(rows_per_task * row_len.max(1))
        .zip(x.par_chunks(rows_per_task * row_len.max(1)))
        .for_each(|(o, xs)| softmax_block(o, xs, row_len, scale));
    out
}

/// The rows of one parallel task. Compiled for AVX-512 and AVX2 as well as the baseline and
/// picked at run time: the exponentials are most of an attention call at 640x480. Every
/// version computes the same values (no fused multiply-adds are introduced, the sums keep
/// their order).
#[multiversion(targets("x86_64+avx512f+avx512bw+avx512dq+avx512vl", "x86_64+avx2+fma"))]
fn softmax_block(o: &mut [f32], xs: &[f32], row_len: usize, scale: f32) {
    for (orow, row) in o.chunks_exact_mut(row_len).zip(xs.chunks_exact(row_len)) {
        let max = row.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v * scale));
        // No running sum in this loop: a float reduction would keep it scalar.
        for (y, &v) in orow.iter_mut().zip(row) {
            *y = exp(v * scale - max);
        }
        let inv = 1.0 / sum8(orow);
        for y in orow.iter_mut() {
            *y *= inv;
        }
    }
}

/// A sum with eight independent accumulators, so the additions vectorise.
#[inline(always)]
pub(crate) fn sum8(xs: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let mut chunks = xs.chunks_exact(8);
    for c in &mut chunks {
        for i in 0..8 {
            acc[i] += c[i];
        }
    }
    acc.iter().sum::<f32>() + chunks.remainder().iter().sum::<f32>()
}

/// Values per parallel task of [`silu`].
const SILU_CHUNK: usize = 1 << 14;

/// SiLU of every value of `x`, in parallel chunks, in AVX2 registers where the CPU has them
/// ([`affine_silu_simd`]) and with [`exp`] elsewhere. candle's SiLU calls libm's expf per
/// element on one thread: 4.5 ms for one 16-channel map of 352x288 on the AMD AVX2 VM.
pub fn silu(x: &[f32]) -> Vec<f32> {
    let mut out = vec![0f32; x.len()];
    out.par_chunks_mut(SILU_CHUNK)
        .zip(x.par_chunks(SILU_CHUNK))
        .for_each(|(o, x)| {
            let done = affine_silu_simd(o, x, 1.0, 0.0);
            for (y, &v) in o[done..].iter_mut().zip(&x[done..]) {
                *y = v / (1.0 + exp(-v));
            }
        });
    out
}

/// `o = silu(a * x + b)` over the whole 8-lane vectors of `x` in AVX2 registers, where the
/// CPU has them (the vectorised loop over the scalar [`exp`] kept its separate products and
/// sums); returns how many values it wrote (the rest are the caller's).
fn affine_silu_simd(o: &mut [f32], x: &[f32], a: f32, b: f32) -> usize {
    #[cfg(target_arch = "x86_64")]
    if let Some(simd) = V3::try_new() {
        return simd.vectorize(|| {
            let (av, bv, one) = (
                simd.splat_f32x8(a),
                simd.splat_f32x8(b),
                simd.splat_f32x8(1.0),
            );
            let (o8, _) = o.as_chunks_mut::<8>();
            let (x8, _) = x.as_chunks::<8>();
            for (y, &v) in o8.iter_mut().zip(x8) {
                let t = simd.mul_add_f32x8(av, pulp::cast(v), bv);
                let e = exp_f32x8(simd, simd.sub_f32x8(simd.splat_f32x8(0.0), t));
                *y = pulp::cast(simd.div_f32x8(t, simd.add_f32x8(one, e)));
            }
            o8.len() * 8
        });
    }
    let _ = (o, x, a, b);
    0
}

/// Mean and 1/sqrt(variance + eps) of one (sample, group) block, with f64 sums. Eight
/// independent accumulators, so the additions pipeline instead of waiting on each other.
#[inline(always)]
fn group_stats(xs: &[f32], eps: f64) -> (f64, f64) {
    let (mut sums, mut sqs) = ([0f64; 8], [0f64; 8]);
    let mut chunks = xs.chunks_exact(8);
    for c in &mut chunks {
        for i in 0..8 {
            let v = c[i] as f64;
            sums[i] += v;
            sqs[i] += v * v;
        }
    }
    let (mut sum, mut sq): (f64, f64) = (sums.iter().sum(), sqs.iter().sum());
    for &v in chunks.remainder() {
        sum += v as f64;
        sq += (v as f64) * (v as f64);
    }
    let n = xs.len() as f64;
    let mean = sum / n;
    (mean, 1.0 / ((sq / n - mean * mean).max(0.0) + eps).sqrt())
}

/// GroupNorm over [B, C, N] (N = spatial size), optionally followed by SiLU: one pass for the
/// statistics (f64 sums) and one for the output, per (sample, group) task.
#[allow(clippy::too_many_arguments)]
pub fn group_norm(
    x: &[f32],
    batch: usize,
    channels: usize,
    spatial: usize,
    groups: usize,
    eps: f64,
    weight: &[f32],
    bias: &[f32],
    silu: bool,
) -> Vec<f32> {
    let per_group = channels / groups;
    let chunk = per_group * spatial;
    let mut out = vec![0f32; batch * channels * spatial];
    out.par_chunks_mut(chunk)
        .zip(x.par_chunks(chunk))
        .enumerate()
        .for_each(|(bg, (o, xs))| {
            let g = bg % groups;
            let channels = g * per_group..(g + 1) * per_group;
            let norm = GroupAffine {
                spatial,
                eps,
                weight: &weight[channels.clone()],
                bias: &bias[channels],
                silu,
            };
            normalise_group(&norm, o, xs);
        });
    out
}

/// What [`normalise_group`] needs of one group: its channels' scale and shift.
struct GroupAffine<'a> {
    spatial: usize,
    eps: f64,
    weight: &'a [f32],
    bias: &'a [f32],
    silu: bool,
}

/// One (sample, group) of [`group_norm`]: its statistics, then every channel's output.
/// Compiled for AVX-512 and AVX2 as well as the baseline and picked at run time. Without
/// SiLU every version does the same operations in the same order (no fused multiply-add),
/// so the results are equal; with SiLU, where the CPU has AVX2, [`affine_silu_simd`] uses the
/// vector exp and fused multiply-adds (within a few ulp of the scalar loop).
#[multiversion(targets("x86_64+avx512f+avx512bw+avx512dq+avx512vl", "x86_64+avx2"))]
fn normalise_group(p: &GroupAffine, o: &mut [f32], xs: &[f32]) {
    let (mean, rstd) = group_stats(xs, p.eps);
    for (c, (&w, &bias)) in p.weight.iter().zip(p.bias).enumerate() {
        let a = (rstd * w as f64) as f32;
        let b = (bias as f64 - mean * rstd * w as f64) as f32;
        let range = c * p.spatial..(c + 1) * p.spatial;
        let (o, x) = (&mut o[range.clone()], &xs[range]);
        let done = if p.silu {
            affine_silu_simd(o, x, a, b)
        } else {
            0
        };
        let pairs = o[done..].iter_mut().zip(&x[done..]);
        // Two loops, not a branch per element, so each one vectorises.
        if p.silu {
            for (y, &v) in pairs {
                let t = a * v + b;
                *y = t / (1.0 + exp(-t));
            }
        } else {
            for (y, &v) in pairs {
                *y = a * v + b;
            }
        }
    }
}

/// Gradient of [`conv2d`] with respect to its input, `[B, Cin, H, W]`, from the output
/// gradient `gy` `[B, Cout, Ho, Wo]`: every output pixel scatters its gradient back through
/// the kernel taps. One task per input plane, so no two tasks write the same memory.
pub fn conv2d_grad_input(gy: &[f32], weight: &[f32], s: ConvShape) -> Vec<f32> {
    let (ho, wo) = s.out_size();
    let kk = s.kernel * s.kernel;
    let plane_in = s.height * s.width;
    let mut gx = vec![0f32; s.batch * s.cin * plane_in];
    gx.par_chunks_mut(plane_in)
        .enumerate()
        .for_each(|(bc, plane)| {
            let (b, ci) = (bc / s.cin, bc % s.cin);
            for co in 0..s.cout {
                let g = &gy[(b * s.cout + co) * ho * wo..(b * s.cout + co + 1) * ho * wo];
                let w = &weight[(co * s.cin + ci) * kk..(co * s.cin + ci + 1) * kk];
                for oy in 0..ho {
                    let g_row = &g[oy * wo..(oy + 1) * wo];
                    for ky in 0..s.kernel {
                        let iy = (oy * s.stride + ky) as isize - s.padding as isize;
                        if iy < 0 || iy >= s.height as isize {
                            continue;
                        }
                        let row = &mut plane[iy as usize * s.width..(iy as usize + 1) * s.width];
                        for kx in 0..s.kernel {
                            let wv = w[ky * s.kernel + kx];
                            let (lo, hi, offset) = valid_columns(kx, wo, s);
                            if lo >= hi {
                                continue;
                            }
                            if s.stride == 1 {
                                let start = (lo as isize + offset) as usize;
                                for (r, &gv) in
                                    row[start..start + (hi - lo)].iter_mut().zip(&g_row[lo..hi])
                                {
                                    *r += wv * gv;
                                }
                            } else {
                                for (ox, &gv) in g_row.iter().enumerate().take(hi).skip(lo) {
                                    let ix = (ox as isize * s.stride as isize + offset) as usize;
                                    row[ix] += wv * gv;
                                }
                            }
                        }
                    }
                }
            }
        });
    gx
}

/// Gradient of [`conv2d`] with respect to its weight, `[Cout, Cin, k, k]`: for each tap, the
/// dot product of the output gradient with the correspondingly shifted input.
pub fn conv2d_grad_weight(x: &[f32], gy: &[f32], s: ConvShape) -> Vec<f32> {
    let (ho, wo) = s.out_size();
    let kk = s.kernel * s.kernel;
    let plane_in = s.height * s.width;
    let mut gw = vec![0f32; s.cout * s.cin * kk];
    gw.par_chunks_mut(kk).enumerate().for_each(|(oc, taps)| {
        let (co, ci) = (oc / s.cin, oc % s.cin);
        for (t, tap) in taps.iter_mut().enumerate() {
            let (ky, kx) = (t / s.kernel, t % s.kernel);
            let (lo, hi, offset) = valid_columns(kx, wo, s);
            if lo >= hi {
                continue;
            }
            let mut acc = 0f64;
            for b in 0..s.batch {
                let g = &gy[(b * s.cout + co) * ho * wo..(b * s.cout + co + 1) * ho * wo];
                let xp = &x[(b * s.cin + ci) * plane_in..(b * s.cin + ci + 1) * plane_in];
                for oy in 0..ho {
                    let iy = (oy * s.stride + ky) as isize - s.padding as isize;
                    if iy < 0 || iy >= s.height as isize {
                        continue;
                    }
                    let x_row = &xp[iy as usize * s.width..(iy as usize + 1) * s.width];
                    let g_row = &g[oy * wo..(oy + 1) * wo];
                    let mut row_acc = 0f32;
                    if s.stride == 1 {
                        let start = (lo as isize + offset) as usize;
                        for (&a, &b) in g_row[lo..hi].iter().zip(&x_row[start..start + (hi - lo)]) {
                            row_acc += a * b;
                        }
                    } else {
                        for (ox, &gv) in g_row.iter().enumerate().take(hi).skip(lo) {
                            row_acc +=
                                gv * x_row[(ox as isize * s.stride as isize + offset) as usize];
                        }
                    }
                    acc += row_acc as f64;
                }
            }
            *tap = acc as f32;
        }
    });
    gw
}

/// The output columns `lo..hi` whose input column `ox * stride + offset` (offset =
/// kx - padding) lies inside the image, and that offset.
fn valid_columns(kx: usize, wo: usize, s: ConvShape) -> (usize, usize, isize) {
    let offset = kx as isize - s.padding as isize;
    let lo = if offset >= 0 {
        0
    } else {
        ((-offset) as usize).div_ceil(s.stride)
    };
    let limit = s.width as isize - offset;
    if limit <= 0 {
        return (0, 0, offset);
    }
    let hi = (limit as usize).div_ceil(s.stride).min(wo);
    (lo, hi, offset)
}

/// Gradients of [`group_norm`] (with its optional SiLU) for the input, weight and bias, from
/// the output gradient `gout`. The statistics are recomputed per (sample, group) task; the
/// weight and bias gradients are summed over tasks afterwards.
#[allow(clippy::too_many_arguments)]
pub fn group_norm_backward(
    x: &[f32],
    gout: &[f32],
    batch: usize,
    channels: usize,
    spatial: usize,
    groups: usize,
    eps: f64,
    weight: &[f32],
    bias: &[f32],
    silu: bool,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let per_group = channels / groups;
    let chunk = per_group * spatial;
    let mut gx = vec![0f32; batch * channels * spatial];
    let partial: Vec<(usize, Vec<f32>, Vec<f32>)> = gx
        .par_chunks_mut(chunk)
        .zip(x.par_chunks(chunk).zip(gout.par_chunks(chunk)))
        .enumerate()
        .map(|(bg, (gxs, (xs, gos)))| {
            let g = bg % groups;
            let (mean, rstd) = group_stats(xs, eps);
            let n = xs.len() as f64;
            let (mut dw, mut db) = (vec![0f32; per_group], vec![0f32; per_group]);
            // First pass: dL/dy after the SiLU, the weight/bias sums and the two means the
            // input gradient needs.
            let (mut mean_dxhat, mut mean_dxhat_xhat) = (0f64, 0f64);
            for c in 0..per_group {
                let ch = g * per_group + c;
                let (w, b) = (weight[ch] as f64, bias[ch] as f64);
                let range = c * spatial..(c + 1) * spatial;
                let (mut sdw, mut sdb) = (0f64, 0f64);
                for (gxv, (&v, &go)) in gxs[range.clone()]
                    .iter_mut()
                    .zip(xs[range.clone()].iter().zip(&gos[range]))
                {
                    let xhat = (v as f64 - mean) * rstd;
                    let mut gy = go as f64;
                    if silu {
                        let y = w * xhat + b;
                        let sig = 1.0 / (1.0 + (-y).exp());
                        gy *= sig * (1.0 + y * (1.0 - sig));
                    }
                    sdw += gy * xhat;
                    sdb += gy;
                    let dxhat = gy * w;
                    mean_dxhat += dxhat;
                    mean_dxhat_xhat += dxhat * xhat;
                    // Park dxhat here; the second pass turns it into dL/dx.
                    *gxv = dxhat as f32;
                }
                dw[c] = sdw as f32;
                db[c] = sdb as f32;
            }
            mean_dxhat /= n;
            mean_dxhat_xhat /= n;
            for (gxv, &v) in gxs.iter_mut().zip(xs) {
                let xhat = (v as f64 - mean) * rstd;
                *gxv = (rstd * (*gxv as f64 - mean_dxhat - xhat * mean_dxhat_xhat)) as f32;
            }
            (g, dw, db)
        })
        .collect();
    let (mut gw, mut gb) = (vec![0f32; channels], vec![0f32; channels]);
    for (g, dw, db) in partial {
        for c in 0..per_group {
            gw[g * per_group + c] += dw[c];
            gb[g * per_group + c] += db[c];
        }
    }
    (gx, gw, gb)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The convolution as its definition, in f64.
    fn reference_conv(x: &[f32], w: &[f32], bias: &[f32], s: ConvShape) -> Vec<f32> {
        let (ho, wo) = s.out_size();
        let mut out = vec![0f32; s.batch * s.cout * ho * wo];
        for b in 0..s.batch {
            for co in 0..s.cout {
                for oy in 0..ho {
                    for ox in 0..wo {
                        let mut sum = f64::from(bias[co]);
                        for ci in 0..s.cin {
                            for ky in 0..s.kernel {
                                for kx in 0..s.kernel {
                                    let iy = (oy * s.stride + ky) as isize - s.padding as isize;
                                    let ix = (ox * s.stride + kx) as isize - s.padding as isize;
                                    if iy < 0 || ix < 0 {
                                        continue;
                                    }
                                    let (iy, ix) = (iy as usize, ix as usize);
                                    if iy >= s.height || ix >= s.width {
                                        continue;
                                    }
                                    let xv = x[((b * s.cin + ci) * s.height + iy) * s.width + ix];
                                    let wv = w[((co * s.cin + ci) * s.kernel + ky) * s.kernel + kx];
                                    sum += f64::from(xv) * f64::from(wv);
                                }
                            }
                        }
                        out[((b * s.cout + co) * ho + oy) * wo + ox] = sum as f32;
                    }
                }
            }
        }
        out
    }

    /// Rows too long for every input channel's rows to stay in the cache: the AVX2 tiles sum
    /// the input channels in chunks, keeping the partial sums in the output. Output blocks of
    /// 6 + 6 + 4 and 6 + 3 channels (the smaller last-block tiles), rows ending at most 8
    /// columns past a whole tile (the one-vector tile).
    #[test]
    fn convolution_in_input_channel_chunks_matches_its_definition() {
        let values = crate::test_util::pattern;
        for (cin, cout, h, w, kernel, stride, padding) in [
            (50, 16, 3, 990, 3, 1, 1),
            (50, 9, 4, 1001, 3, 2, 1),
            (50, 16, 2, 1990, 1, 1, 0),
            (12, 16, 5, 21, 3, 1, 1),
        ] {
            let s = ConvShape {
                batch: 2,
                cin,
                cout,
                height: h,
                width: w,
                kernel,
                stride,
                padding,
            };
            if w > 900 {
                assert!(
                    input_channel_chunk(s, w + 2 * padding) < cin,
                    "{s:?} is not chunked"
                );
            }
            let x = values(s.batch * cin * h * w, 1);
            let weight = values(cout * cin * kernel * kernel, 2);
            let bias = values(cout, 3);
            let want = reference_conv(&x, &weight, &bias, s);
            // The route this CPU picks, and the AVX2 tile also where AVX-512 hands it to gemm.
            for tile in [simd_tile(s), avx2_tile(s)] {
                let ours = conv2d_in(&x, &weight, Some(&bias), s, tile);
                let worst = ours
                    .iter()
                    .zip(&want)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0f32, f32::max);
                assert!(worst < 1e-3, "{s:?} in {tile:?}: worst difference {worst}");
            }
        }
    }

    #[test]
    fn exp_is_within_a_few_ulp_of_libm() {
        let mut worst = 0f32;
        for i in -870_000..=880_000 {
            let x = i as f32 * 1e-4;
            let (ours, want) = (exp(x), x.exp());
            worst = worst.max(((ours - want) / want).abs());
        }
        assert!(worst < 4e-7, "worst relative error {worst}");
        assert!(exp(-200.0) > 0.0 && exp(-200.0) < 1e-37);
        assert!(exp(f32::NAN).is_nan());
        assert!(exp(200.0).is_finite());
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn vector_exp_is_within_a_few_ulp_of_libm() {
        let Some(simd) = V3::try_new() else {
            return;
        };
        let mut worst = 0f32;
        // Up to 88, where both versions clamp.
        for i in (-870_000..=879_992).step_by(8) {
            let x: [f32; 8] = std::array::from_fn(|l| (i + l as i32) as f32 * 1e-4);
            let ours: [f32; 8] = pulp::cast(simd.vectorize(|| exp_f32x8(simd, pulp::cast(x))));
            for (o, x) in ours.iter().zip(x) {
                worst = worst.max(((o - x.exp()) / x.exp()).abs());
            }
        }
        assert!(worst < 4e-7, "worst relative error {worst}");
        let edges: [f32; 8] = pulp::cast(simd.vectorize(|| {
            exp_f32x8(
                simd,
                pulp::cast([-200f32, 200.0, 0.0, -87.0, 88.0, 1.0, -1.0, 0.5]),
            )
        }));
        assert!(edges[0] > 0.0 && edges[0] < 1e-37);
        assert!(edges[1].is_finite() && edges[4].is_finite());
        assert_eq!(edges[2], 1.0);
    }
}
