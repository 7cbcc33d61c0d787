//! Depth ranges: the [min, max] metres window a backend normalises depth into.

/// Named ranges from the DidSee paper, or an explicit one.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum DepthRangePreset {
    /// The backend's own default (the trained range of a model; for `fill`, no clipping).
    Auto = 0,
    /// `range_min_m` / `range_max_m` from the header.
    Explicit = 1,
    /// TransCG, [0.3, 1.5] m.
    TransCg = 2,
    /// ClearPose, [0.3, 1.5] m.
    ClearPose = 3,
    /// DREDS, [0.0, 3.5] m.
    Dreds = 4,
    /// STD, [0.2, 2.0] m.
    Std = 5,
}

impl DepthRangePreset {
    pub const ALLOWED: &'static str =
        "0 (auto), 1 (explicit), 2 (transcg), 3 (clearpose), 4 (dreds), 5 (std)";

    pub fn from_wire(v: u32) -> Option<Self> {
        use DepthRangePreset::*;
        Some(match v {
            0 => Auto,
            1 => Explicit,
            2 => TransCg,
            3 => ClearPose,
            4 => Dreds,
            5 => Std,
            _ => return None,
        })
    }

    /// Parses the names the CLI accepts (case-insensitive).
    pub fn from_name(name: &str) -> Option<Self> {
        use DepthRangePreset::*;
        Some(match name.to_ascii_lowercase().as_str() {
            "auto" => Auto,
            "transcg" => TransCg,
            "clearpose" => ClearPose,
            "dreds" => Dreds,
            "std" => Std,
            _ => return None,
        })
    }

    /// The preset's window, `None` for `Auto` and `Explicit`.
    pub fn range(self) -> Option<DepthRange> {
        use DepthRangePreset::*;
        let (min_m, max_m) = match self {
            Auto | Explicit => return None,
            TransCg | ClearPose => (0.3, 1.5),
            Dreds => (0.0, 3.5),
            Std => (0.2, 2.0),
        };
        Some(DepthRange { min_m, max_m })
    }
}

/// A depth window in metres, `0 <= min_m < max_m`, both finite.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthRange {
    pub min_m: f32,
    pub max_m: f32,
}

impl DepthRange {
    /// Largest depth any request may name: beyond every RGB-D sensor's reach.
    pub const MAX_M: f32 = 100.0;

    pub fn new(min_m: f32, max_m: f32) -> Result<Self, String> {
        if !(min_m.is_finite() && max_m.is_finite()) {
            return Err(format!(
                "depth range: [{min_m}, {max_m}] m must be finite numbers"
            ));
        }
        if !(0.0 <= min_m && min_m < max_m && max_m <= Self::MAX_M) {
            return Err(format!(
                "depth range: [{min_m}, {max_m}] m must satisfy 0 <= min < max <= {}",
                Self::MAX_M
            ));
        }
        Ok(Self { min_m, max_m })
    }

    pub fn contains(&self, d_m: f32) -> bool {
        d_m >= self.min_m && d_m <= self.max_m
    }

    /// Maps metres to [-1, 1] (the model's normalised depth).
    pub fn normalise(&self, d_m: f32) -> f32 {
        2.0 * (d_m - self.min_m) / (self.max_m - self.min_m) - 1.0
    }

    /// Inverse of `normalise`, clipping to the window first.
    pub fn denormalise(&self, n: f32) -> f32 {
        let n = n.clamp(-1.0, 1.0);
        (n + 1.0) * 0.5 * (self.max_m - self.min_m) + self.min_m
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_have_the_paper_ranges() {
        assert_eq!(
            DepthRangePreset::TransCg.range(),
            Some(DepthRange {
                min_m: 0.3,
                max_m: 1.5
            })
        );
        assert_eq!(DepthRangePreset::Dreds.range().map(|r| r.max_m), Some(3.5));
        assert_eq!(DepthRangePreset::Std.range().map(|r| r.min_m), Some(0.2));
        assert_eq!(DepthRangePreset::Auto.range(), None);
        for v in 0..6 {
            assert_eq!(DepthRangePreset::from_wire(v).map(|p| p as u32), Some(v));
        }
        assert_eq!(DepthRangePreset::from_wire(6), None);
        assert_eq!(
            DepthRangePreset::from_name("ClearPose"),
            Some(DepthRangePreset::ClearPose)
        );
    }

    #[test]
    fn explicit_range_is_checked() {
        assert!(DepthRange::new(0.3, 1.5).is_ok());
        assert!(DepthRange::new(1.5, 0.3).is_err());
        assert!(DepthRange::new(-0.1, 1.0).is_err());
        assert!(DepthRange::new(0.0, f32::NAN).is_err());
        assert!(DepthRange::new(0.0, 1000.0).is_err());
    }

    #[test]
    fn normalise_round_trips() {
        let r = DepthRange::new(0.3, 1.5).unwrap();
        assert!((r.normalise(0.3) + 1.0).abs() < 1e-6);
        assert!((r.normalise(1.5) - 1.0).abs() < 1e-6);
        assert!((r.denormalise(r.normalise(0.77)) - 0.77).abs() < 1e-6);
        assert!((r.denormalise(5.0) - 1.5).abs() < 1e-6);
    }
}
