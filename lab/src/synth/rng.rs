//! Deterministic randomness: a SplitMix64 stream per frame (seeded from the dataset seed and the
//! frame index only) and hash-based value noise, so every frame regenerates alone and in any
//! order.

/// The SplitMix64 finaliser: a good 64-bit mix of `x`.
pub fn mix64(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 31)
}

/// SplitMix64 (Steele, Lea, Flood 2014): tiny, fast, and plenty for scene sampling.
#[derive(Debug, Clone)]
pub struct Rng {
    state: u64,
}

impl Rng {
    pub fn new(seed: u64) -> Self {
        Self { state: seed }
    }

    /// The stream of frame `index` of the dataset with `seed`: depends on nothing else.
    pub fn for_frame(seed: u64, index: u64) -> Self {
        Self::new(mix64(
            seed ^ mix64(index.wrapping_add(0x5EED_F4A3_E000_0001)),
        ))
    }

    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub fn f32(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32
    }

    /// Uniform in [lo, hi).
    pub fn range(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * self.f32()
    }

    /// Uniform integer in lo..=hi.
    pub fn int(&mut self, lo: u32, hi: u32) -> u32 {
        lo + (self.next_u64() % u64::from(hi - lo + 1)) as u32
    }

    pub fn chance(&mut self, p: f32) -> bool {
        self.f32() < p
    }

    /// Standard normal (Box-Muller).
    pub fn gauss(&mut self) -> f32 {
        let u1 = self.f32().max(1e-7);
        let u2 = self.f32();
        (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
    }
}

/// Uniform [0, 1) from a lattice point and a salt.
pub fn hash01(x: i32, y: i32, salt: u64) -> f32 {
    let h = mix64(salt ^ ((x as u32 as u64) << 32 | y as u32 as u64));
    (h >> 40) as f32 / (1u64 << 24) as f32
}

/// Smooth value noise in [0, 1): bilinear between hashed lattice values, smoothstep weights.
pub fn value_noise(x: f32, y: f32, salt: u64) -> f32 {
    let (xf, yf) = (x.floor(), y.floor());
    let (ix, iy) = (xf as i32, yf as i32);
    let s = |t: f32| t * t * (3.0 - 2.0 * t);
    let (tx, ty) = (s(x - xf), s(y - yf));
    let a = hash01(ix, iy, salt);
    let b = hash01(ix + 1, iy, salt);
    let c = hash01(ix, iy + 1, salt);
    let d = hash01(ix + 1, iy + 1, salt);
    let top = a + (b - a) * tx;
    let bottom = c + (d - c) * tx;
    top + (bottom - top) * ty
}

/// Three octaves of value noise, normalised to [0, 1).
pub fn fbm(x: f32, y: f32, salt: u64) -> f32 {
    let n = value_noise(x, y, salt)
        + 0.5 * value_noise(2.03 * x, 2.03 * y, salt ^ 0x1111)
        + 0.25 * value_noise(4.07 * x, 4.07 * y, salt ^ 0x2222);
    n / 1.75
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn streams_are_reproducible_and_frames_differ() {
        let a: Vec<u64> = (0..4).map(|_| Rng::for_frame(1, 5).next_u64()).collect();
        assert!(a.windows(2).all(|w| w[0] == w[1]));
        assert_ne!(
            Rng::for_frame(1, 5).next_u64(),
            Rng::for_frame(1, 6).next_u64()
        );
        assert_ne!(
            Rng::for_frame(1, 5).next_u64(),
            Rng::for_frame(2, 5).next_u64()
        );
        let mut r = Rng::new(3);
        for _ in 0..1000 {
            let v = r.f32();
            assert!((0.0..1.0).contains(&v));
            let n = value_noise(v * 10.0, v * 7.0, 9);
            assert!((0.0..1.0).contains(&n));
            assert!((2..=5).contains(&r.int(2, 5)));
        }
    }
}
