//! The methods one run compares: a backend run in this process, or a running daemon reached
//! through the client. In-process ones are all built by [`in_process`].

use std::path::Path;
use std::time::Duration;

use didsee_client::{Client, ClientOptions, Frame};
use didsee_proto::{ColorEncoding, DepthRange};

use crate::data::Sample;
use crate::LabError;
use didsee_backends::fusion::FusionSettings;
use didsee_backends::{build, Backend, BackendInput, BackendOutput, BackendSpec};

/// Something that completes a sample's depth.
pub trait Predictor {
    /// Row name in the report.
    fn name(&self) -> &str;
    /// Completes `input_depth_m` (the sample's raw depth, NaN outside `range`) into `out`.
    fn predict(
        &mut self,
        sample: &Sample,
        input_depth_m: &[f32],
        range: DepthRange,
        want_classes: bool,
        out: &mut BackendOutput,
    ) -> Result<(), LabError>;
}

/// A backend in this process.
pub struct InProcess {
    name: String,
    backend: Box<dyn Backend>,
    /// `NAME:model`: the network's own depth, not fused with the sensor.
    model_only: bool,
}

impl Predictor for InProcess {
    fn name(&self) -> &str {
        &self.name
    }
    fn predict(
        &mut self,
        sample: &Sample,
        input_depth_m: &[f32],
        range: DepthRange,
        want_classes: bool,
        out: &mut BackendOutput,
    ) -> Result<(), LabError> {
        out.clear();
        let input = BackendInput {
            width: sample.width,
            height: sample.height,
            color: &sample.rgb,
            color_encoding: ColorEncoding::Rgb8,
            depth_m: input_depth_m,
            range: Some(range),
            want_semantic: want_classes,
            model_only: self.model_only,
        };
        self.backend
            .complete(&input, out)
            .map_err(|e| LabError::Predict {
                method: self.name.clone(),
                reason: format!("{} on {}: {e}", self.backend.name(), sample.id),
            })
    }
}

/// A running daemon: measures exactly what a robot would get, transport included.
pub struct Daemon {
    name: String,
    client: Client,
}

impl Predictor for Daemon {
    fn name(&self) -> &str {
        &self.name
    }
    fn predict(
        &mut self,
        sample: &Sample,
        input_depth_m: &[f32],
        range: DepthRange,
        want_classes: bool,
        out: &mut BackendOutput,
    ) -> Result<(), LabError> {
        out.clear();
        let k = sample.intrinsics;
        let mut frame = Frame::metres(
            sample.width as u32,
            sample.height as u32,
            &sample.rgb,
            input_depth_m,
        )
        .with_range_m(range)
        .with_intrinsics(k.fx, k.fy, k.cx, k.cy);
        if want_classes {
            frame = frame.with_semantic();
        }
        let done = self
            .client
            .complete(&frame)
            .map_err(|e| LabError::Predict {
                method: self.name.clone(),
                reason: format!("{}: {e}", sample.id),
            })?;
        out.depth_m = done.depth_m;
        if let Some(c) = done.class_map {
            out.num_classes = c.iter().copied().max().map_or(0, |m| u32::from(m) + 1);
            out.class_map = c;
        }
        out.range = done.range;
        // The daemon's own model time, not the round trip: comparable with in-process rows.
        out.model = Duration::from_micros(u64::from(done.timings.model_us));
        out.preprocess = Duration::from_micros(u64::from(done.timings.preprocess_us));
        Ok(())
    }
}

/// Builds the in-process backend `name` (`NAME:model` for its unfused output); `model` is the
/// model backend's folder, `device` where it runs, `dtype` its precision, `steps` its inference
/// steps and `fusion`
/// how its fused output is made. Every
/// in-process method of `didsee eval` is built here.
pub fn in_process(
    name: &str,
    model: Option<&Path>,
    device: Option<&str>,
    dtype: Option<&str>,
    steps: Option<usize>,
    fusion: FusionSettings,
) -> Result<Box<dyn Predictor>, LabError> {
    let (base, model_only) = match name.strip_suffix(":model") {
        Some(base) => (base, true),
        None => (name, false),
    };
    let spec = BackendSpec {
        name: base.to_string(),
        model: model.map(Path::to_path_buf),
        device: device.map(str::to_string),
        dtype: dtype.map(str::to_string),
        steps,
        fusion,
        ..Default::default()
    };
    let backend = build(&spec).map_err(|e| {
        // The registry's own messages already name the flag.
        let e = e.to_string();
        LabError::Options(if e.starts_with("--backend") {
            e
        } else {
            format!("--backend {name}: {e}")
        })
    })?;
    Ok(Box::new(InProcess {
        name: name.to_string(),
        backend,
        model_only,
    }))
}

/// Connects to the daemon on `service`; `backend`, when given, must be the one it runs.
pub fn daemon(
    service: &str,
    backend: Option<&str>,
    timeout: Duration,
) -> Result<Box<dyn Predictor>, LabError> {
    let fail = |reason: String| LabError::Predict {
        method: format!("daemon '{service}'"),
        reason,
    };
    let options = ClientOptions {
        timeout,
        ..Default::default()
    };
    let mut client = Client::connect_with(service, options).map_err(|e| fail(e.to_string()))?;
    let status = client.status().map_err(|e| fail(e.to_string()))?;
    if let Some(b) = backend {
        if b != status.backend {
            return Err(fail(format!(
                "--backend {b}, but this daemon runs '{}': start it with `didsee serve \
                 --backend {b} --service {service}` or drop --backend",
                status.backend
            )));
        }
    }
    Ok(Box::new(Daemon {
        name: format!("{} (daemon)", status.backend),
        client,
    }))
}

/// The baseline row: the raw input depth itself, holes and all.
pub const RAW_INPUT: &str = "raw input depth";

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_unknown_backend_is_named_once() {
        let e = in_process("magic", None, None, None, None, FusionSettings::default())
            .err()
            .expect("refused")
            .to_string();
        assert_eq!(e.matches("--backend magic").count(), 1, "{e}");
        assert!(e.contains("allowed"), "{e}");
    }
}
