//! The fusion rule's settings on the command line (`serve`, `bench model`, `eval`).

use clap::Args;
use didsee_backends::fusion::FusionSettings;

/// How the model backend fuses its depth with the sensor's (docs/protocol.md, "Fusion").
#[derive(Args, Debug, Clone)]
pub struct FusionArgs {
    /// Fusion: how far around a region of model depth (pixels) the sensor depth its offset is
    /// fitted on lies.
    #[arg(long, default_value_t = FusionSettings::default().ring_px)]
    pub fusion_ring_px: usize,
    /// Fusion: over how many pixels into a region of model depth its offset fades out (0:
    /// the whole region is shifted). The offset moves only the sensor's holes on surfaces
    /// the class map trusts, never transparent or specular pixels.
    #[arg(long, default_value_t = FusionSettings::default().fade_px)]
    pub fusion_fade_px: usize,
    /// Fusion: shrink the class map's transparent and specular area by this many pixels
    /// before use (its outline is blurred).
    #[arg(long, default_value_t = FusionSettings::default().erode_px)]
    pub fusion_erode_px: usize,
    /// Fusion: how much nearer a transparent or specular colour than a background or diffuse
    /// one a pixel of the decoded class image must be before the sensor's depth there is
    /// replaced (0: the class map as it is; more trusts the sensor where the class map is
    /// unsure). Palette colours span [-1, 1] per channel; black to green is 2. Models whose
    /// class map a class refiner reads (the embedded one) ignore it: set `class_bias` in
    /// their class_refiner/config.json instead.
    #[arg(long, default_value_t = FusionSettings::default().class_margin, allow_negative_numbers = true, value_parser = class_margin)]
    pub fusion_class_margin: f32,
    /// Fusion: on a transparent or specular pixel the sensor measured, the network's depth
    /// replaces the sensor's only where it is nearer by more than this many metres at 1 m,
    /// scaled by the square of the sensor's depth like its noise (4x at 2 m). Such surfaces
    /// make a sensor read too deep, never too near. `off`: the class map alone decides.
    #[arg(long, default_value_t = SeeThrough(FusionSettings::default().see_through_m), allow_negative_numbers = true, value_parser = see_through_m)]
    pub fusion_see_through_m: SeeThrough,
    /// Fusion: compare the sensor with the network's depth shifted by the median of sensor
    /// minus network over the measured pixels the class map trusts (`on`), in the
    /// see-through test and for a hole whose ring is too small, or with the network's depth
    /// as it is (`off`). Transparent and specular pixels take the network's own depth.
    #[arg(long, action = clap::ArgAction::Set, default_value = on_off(FusionSettings::default().frame_offset), value_parser = on_off_flag)]
    pub fusion_frame_offset: bool,
}

impl FusionArgs {
    pub fn settings(&self) -> FusionSettings {
        FusionSettings {
            ring_px: self.fusion_ring_px,
            fade_px: self.fusion_fade_px,
            erode_px: self.fusion_erode_px,
            class_margin: self.fusion_class_margin,
            see_through_m: self.fusion_see_through_m.0,
            frame_offset: self.fusion_frame_offset,
            ..FusionSettings::default()
        }
    }
}

/// `--fusion-see-through-m`: metres, or off.
#[derive(Debug, Clone, Copy)]
pub struct SeeThrough(Option<f32>);

impl std::fmt::Display for SeeThrough {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.0 {
            Some(m) => write!(f, "{m}"),
            None => f.write_str("off"),
        }
    }
}

fn see_through_m(s: &str) -> Result<SeeThrough, String> {
    if s == "off" {
        return Ok(SeeThrough(None));
    }
    match s.parse::<f32>() {
        Ok(m) if (0.0..=10.0).contains(&m) => Ok(SeeThrough(Some(m))),
        _ => Err(format!("{s:?}: must be metres from 0 to 10, or off")),
    }
}

/// A class margin on the command line: a finite distance within [-2, 2].
fn class_margin(s: &str) -> Result<f32, String> {
    match s.parse::<f32>() {
        Ok(m) if (-2.0..=2.0).contains(&m) => Ok(m),
        _ => Err(format!("{s:?}: must be a number from -2 to 2")),
    }
}

fn on_off(on: bool) -> &'static str {
    if on {
        "on"
    } else {
        "off"
    }
}

/// `on` or `off`.
fn on_off_flag(s: &str) -> Result<bool, String> {
    match s {
        "on" => Ok(true),
        "off" => Ok(false),
        _ => Err(format!("{s:?}: must be on or off")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        fusion: FusionArgs,
    }

    fn parse(args: &[&str]) -> Result<FusionSettings, String> {
        Cli::try_parse_from(std::iter::once("didsee").chain(args.iter().copied()))
            .map(|c| c.fusion.settings())
            .map_err(|e| e.to_string())
    }

    #[test]
    fn fusion_settings_default_to_the_library_and_bad_values_name_the_flag() {
        let defaults = parse(&[]).expect("no flags");
        assert!(defaults.frame_offset);
        assert_eq!(
            defaults.see_through_m,
            FusionSettings::default().see_through_m
        );
        let off = parse(&[
            "--fusion-frame-offset",
            "off",
            "--fusion-see-through-m",
            "off",
        ])
        .expect("off");
        assert!(!off.frame_offset);
        assert_eq!(off.see_through_m, None);
        let e = parse(&["--fusion-frame-offset", "yes"]).expect_err("not on/off");
        assert!(
            e.contains("--fusion-frame-offset") && e.contains("on or off"),
            "{e}"
        );
        let e = parse(&["--fusion-class-margin", "3"]).expect_err("out of range");
        assert!(
            e.contains("--fusion-class-margin") && e.contains("-2 to 2"),
            "{e}"
        );
    }
}
