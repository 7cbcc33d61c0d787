//! Side-by-side PNGs for a person: RGB | raw | prediction | GT | error, with colour bars.

use std::path::{Path, PathBuf};

use didsee_proto::DepthRange;

use crate::data::Sample;
use crate::io::{preview::turbo, write};
use crate::LabError;

/// Absolute error (metres) at the top of the error colour bar.
pub const ERROR_BAR_MAX_M: f32 = 0.10;
const GAP_PX: usize = 2;
const BACKGROUND: [u8; 3] = [40, 40, 40];
const INK: [u8; 3] = [235, 235, 235];

/// `vis/0003_scene1-0-d435_fill.png`: index first so the files sort like the samples.
pub fn file_name(index: usize, id: &str, method: &str) -> PathBuf {
    let clean = |s: &str| -> String {
        s.chars()
            .map(|c| if c.is_ascii_alphanumeric() { c } else { '-' })
            .collect()
    };
    PathBuf::from("vis").join(format!("{index:04}_{}_{}.png", clean(id), clean(method)))
}

/// 3x5 glyphs for the bar labels: digits, '.', ' ', 'm'.
fn glyph(c: char) -> [u8; 5] {
    match c {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 1, 1],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        '.' => [0, 0, 0, 0, 2],
        'm' => [0, 0, 7, 7, 5],
        _ => [0; 5],
    }
}

struct Canvas {
    w: usize,
    h: usize,
    px: Vec<u8>,
}

impl Canvas {
    fn set(&mut self, x: usize, y: usize, c: [u8; 3]) {
        if x < self.w && y < self.h {
            let i = 3 * (y * self.w + x);
            self.px[i..i + 3].copy_from_slice(&c);
        }
    }
    fn text_width(s: &str, scale: usize) -> usize {
        s.chars().count() * 4 * scale
    }
    fn text(&mut self, x0: usize, y0: usize, s: &str, scale: usize) {
        for (k, c) in s.chars().enumerate() {
            for (row, bits) in glyph(c).iter().enumerate() {
                for col in 0..3 {
                    if bits & (4 >> col) != 0 {
                        for dy in 0..scale {
                            for dx in 0..scale {
                                let x = x0 + (4 * k + col) * scale + dx;
                                self.set(x, y0 + row * scale + dy, INK);
                            }
                        }
                    }
                }
            }
        }
    }
    fn panel(&mut self, x0: usize, w: usize, h: usize, colours: impl Iterator<Item = [u8; 3]>) {
        for (i, c) in colours.enumerate().take(w * h) {
            self.set(x0 + i % w, i / w, c);
        }
    }
    /// A horizontal colour bar from `x0` over `len` pixels with its end values written under it.
    fn bar(
        &mut self,
        x0: usize,
        len: usize,
        y0: usize,
        bar_h: usize,
        (lo, hi): (&str, &str),
        scale: usize,
    ) {
        for dx in 0..len {
            let c = turbo(dx as f32 / (len.max(2) - 1) as f32);
            for dy in 0..bar_h {
                self.set(x0 + dx, y0 + dy, c);
            }
        }
        let ty = y0 + bar_h + 2;
        self.text(x0, ty, lo, scale);
        let hw = Self::text_width(hi, scale);
        // A margin keeps this label clear of the next bar's first label.
        self.text((x0 + len).saturating_sub(hw + 3 * scale), ty, hi, scale);
    }
}

fn depth_colour(d: f32, range: DepthRange) -> [u8; 3] {
    if d.is_finite() && d > 0.0 {
        turbo((d - range.min_m) / (range.max_m - range.min_m).max(1e-6))
    } else {
        [0, 0, 0]
    }
}

/// Colours of the source panel: the sensor's depth grey, the model's orange, a fill's cyan.
pub const SOURCE_COLOURS: [[u8; 3]; 3] = [[128, 128, 128], [255, 140, 0], [0, 200, 255]];

/// Writes the panels for one sample and one method: RGB, raw, prediction, GT, error, and the
/// source map when the method gave one (`source_map` of `width * height`, else empty). Depth
/// panels share the turbo map over the dataset's range (black = no depth); the error panel maps
/// |p - g| over [0, ERROR_BAR_MAX_M] on valid-GT pixels (a missing prediction counts as 0 m, as
/// in the metrics), black where GT is invalid; the source panel uses [`SOURCE_COLOURS`].
pub fn side_by_side(
    path: &Path,
    sample: &Sample,
    input_m: &[f32],
    pred_m: &[f32],
    source_map: &[u8],
    valid_gt: &[bool],
    range: DepthRange,
) -> Result<(), LabError> {
    let (w, h) = (sample.width, sample.height);
    let with_source = source_map.len() == w * h;
    let panels = if with_source { 6 } else { 5 };
    let scale = if w >= 160 { 2 } else { 1 };
    let bar_h = (h / 16).max(4);
    let label_h = 5 * scale + 4;
    let mut c = Canvas {
        w: panels * w + (panels - 1) * GAP_PX,
        h: h + GAP_PX + bar_h + label_h,
        px: Vec::new(),
    };
    c.px = BACKGROUND.repeat(c.w * c.h);
    let x = |k: usize| k * (w + GAP_PX);
    c.panel(
        x(0),
        w,
        h,
        sample.rgb.chunks_exact(3).map(|p| [p[0], p[1], p[2]]),
    );
    c.panel(x(1), w, h, input_m.iter().map(|&d| depth_colour(d, range)));
    c.panel(x(2), w, h, pred_m.iter().map(|&d| depth_colour(d, range)));
    let gt = sample.gt_depth_m.iter().zip(valid_gt);
    c.panel(
        x(3),
        w,
        h,
        gt.map(|(&g, &v)| if v { depth_colour(g, range) } else { [0; 3] }),
    );
    let err = pred_m
        .iter()
        .zip(&sample.gt_depth_m)
        .zip(valid_gt)
        .map(|((&p, &g), &v)| {
            if !v {
                return [0; 3];
            }
            let p = if p.is_finite() { p.max(0.0) } else { 0.0 };
            turbo((p - g).abs() / ERROR_BAR_MAX_M)
        });
    c.panel(x(4), w, h, err);
    if with_source {
        let colour = |&s: &u8| SOURCE_COLOURS.get(s as usize).copied().unwrap_or([0; 3]);
        c.panel(x(5), w, h, source_map.iter().map(colour));
    }
    let y = h + GAP_PX;
    let lo = format!("{:.2}", range.min_m);
    let hi = format!("{:.2} m", range.max_m);
    c.bar(x(1), x(4) - GAP_PX - x(1), y, bar_h, (&lo, &hi), scale);
    let err_hi = format!("{ERROR_BAR_MAX_M:.2} m");
    c.bar(x(4), w, y, bar_h, ("0", &err_hi), scale);
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| LabError::write(dir, e))?;
    }
    write::rgb8(path, c.w, c.h, c.px)
}
