//! The checkpoint's own config files, deserialised as diffusers writes them.
//!
//! Sizes come from here and nowhere else, so the same code loads SD2 and the tiny test models.
//! Values this implementation does not support are errors that name the field.

use serde::Deserialize;

use crate::error::{unsupported, Result};

/// An int or a per-block list (diffusers accepts both for head counts).
#[derive(Debug, Clone, Deserialize, serde::Serialize)]
#[serde(untagged)]
pub enum PerBlock {
    One(usize),
    Each(Vec<usize>),
}

impl PerBlock {
    pub fn expand(&self, blocks: usize) -> Vec<usize> {
        match self {
            Self::One(v) => vec![*v; blocks],
            Self::Each(v) => v.clone(),
        }
    }
}

fn default_groups() -> usize {
    32
}
fn default_norm_eps() -> f64 {
    1e-5
}
fn default_true() -> bool {
    true
}
fn default_layers() -> usize {
    2
}
fn default_cross_dim() -> usize {
    1280
}
fn default_heads() -> PerBlock {
    PerBlock::One(8)
}
fn default_act() -> String {
    "silu".into()
}

/// A count diffusers takes as one value or one per block, where this implementation runs one
/// value for every block: a list of equal values reads as that value; an uneven list is
/// refused naming the field.
fn uniform_per_block<'de, D: serde::Deserializer<'de>>(
    field: &'static str,
    d: D,
) -> std::result::Result<usize, D::Error> {
    match PerBlock::deserialize(d)? {
        PerBlock::One(v) => Ok(v),
        PerBlock::Each(v) => match v.split_first() {
            Some((&first, rest)) if rest.iter().all(|&x| x == first) => Ok(first),
            _ => Err(serde::de::Error::custom(format!(
                "{field}: {v:?}; allowed one integer, or a list of equal integers (one per block)"
            ))),
        },
    }
}

fn layers_per_block<'de, D: serde::Deserializer<'de>>(
    d: D,
) -> std::result::Result<usize, D::Error> {
    uniform_per_block("layers_per_block", d)
}

fn cross_attention_dim<'de, D: serde::Deserializer<'de>>(
    d: D,
) -> std::result::Result<usize, D::Error> {
    uniform_per_block("cross_attention_dim", d)
}

/// Tells a field given as `null` (`Some(None)`) from an absent one (`None`, via `default`).
fn present_or_null<'de, D: serde::Deserializer<'de>, T: Deserialize<'de>>(
    d: D,
) -> std::result::Result<Option<Option<T>>, D::Error> {
    Option::<T>::deserialize(d).map(Some)
}

/// `unet/config.json` of a diffusers `UNet2DConditionModel`.
#[derive(Debug, Clone, Deserialize, serde::Serialize)]
pub struct UNetConfig {
    pub in_channels: usize,
    pub out_channels: usize,
    pub block_out_channels: Vec<usize>,
    pub down_block_types: Vec<String>,
    pub up_block_types: Vec<String>,
    /// One value, or one per block (diffusers accepts both): this implementation runs the
    /// same count in every block.
    #[serde(default = "default_layers", deserialize_with = "layers_per_block")]
    pub layers_per_block: usize,
    /// In SD2 checkpoints this is the number of heads per block (diffusers' naming quirk).
    #[serde(default = "default_heads")]
    pub attention_head_dim: PerBlock,
    #[serde(default)]
    pub num_attention_heads: Option<PerBlock>,
    /// One value, or one per block, which must all be equal.
    #[serde(
        default = "default_cross_dim",
        deserialize_with = "cross_attention_dim"
    )]
    pub cross_attention_dim: usize,
    #[serde(default = "default_groups")]
    pub norm_num_groups: usize,
    #[serde(default = "default_norm_eps")]
    pub norm_eps: f64,
    #[serde(default)]
    pub use_linear_projection: bool,
    #[serde(default = "default_true")]
    pub flip_sin_to_cos: bool,
    #[serde(default)]
    pub freq_shift: f64,
    #[serde(default)]
    pub upcast_attention: bool,
    #[serde(default)]
    pub class_embed_type: Option<String>,
    #[serde(default)]
    pub projection_class_embeddings_input_dim: Option<usize>,
    #[serde(default = "default_act")]
    pub act_fn: String,
    /// Absent: diffusers' default mid block; `null`: no mid block at all (as in diffusers).
    #[serde(
        default,
        deserialize_with = "present_or_null",
        skip_serializing_if = "Option::is_none"
    )]
    pub mid_block_type: Option<Option<String>>,
    #[serde(default)]
    pub addition_embed_type: Option<String>,
    #[serde(default)]
    pub time_embedding_type: Option<String>,
    #[serde(default)]
    pub resnet_time_scale_shift: Option<String>,
    #[serde(default)]
    pub transformer_layers_per_block: Option<PerBlock>,
    #[serde(default)]
    pub only_cross_attention: Option<serde_json::Value>,
    #[serde(default)]
    pub dual_cross_attention: Option<bool>,
    #[serde(default)]
    pub encoder_hid_dim: Option<usize>,
    /// Fields SD2 leaves at their defaults; anything else is refused rather than ignored.
    #[serde(flatten)]
    pub other: std::collections::BTreeMap<String, serde_json::Value>,
}

/// (field, the value SD2 has) pairs that must hold when present.
const UNET_FIXED: &[(&str, &str)] = &[
    ("center_input_sample", "false"),
    ("class_embeddings_concat", "false"),
    ("conv_in_kernel", "3"),
    ("conv_out_kernel", "3"),
    ("downsample_padding", "1"),
    ("mid_block_scale_factor", "1"),
    ("resnet_out_scale_factor", "1.0"),
    ("resnet_skip_time_act", "false"),
    ("time_cond_proj_dim", "null"),
    ("time_embedding_act_fn", "null"),
    ("time_embedding_dim", "null"),
    ("timestep_post_act", "null"),
    ("attention_type", "\"default\""),
    ("num_class_embeds", "null"),
    ("cross_attention_norm", "null"),
];

impl UNetConfig {
    /// Heads per down block (SD2 convention: `attention_head_dim` holds head counts when
    /// `num_attention_heads` is absent, as diffusers does).
    pub fn heads(&self) -> Vec<usize> {
        self.num_attention_heads
            .as_ref()
            .unwrap_or(&self.attention_head_dim)
            .expand(self.block_out_channels.len())
    }

    /// Rejects what this implementation cannot run, naming the field.
    pub fn check(&self) -> Result<()> {
        const F: &str = "unet/config.json";
        let n = self.block_out_channels.len();
        if n == 0 || self.down_block_types.len() != n || self.up_block_types.len() != n {
            return Err(unsupported(
                F,
                "down_block_types/up_block_types",
                (&self.down_block_types, &self.up_block_types),
                "one down and one up block per entry of block_out_channels",
            ));
        }
        for t in &self.down_block_types {
            if t != "CrossAttnDownBlock2D" && t != "DownBlock2D" {
                return Err(unsupported(
                    F,
                    "down_block_types",
                    t,
                    "CrossAttnDownBlock2D, DownBlock2D",
                ));
            }
        }
        for t in &self.up_block_types {
            if t != "CrossAttnUpBlock2D" && t != "UpBlock2D" {
                return Err(unsupported(
                    F,
                    "up_block_types",
                    t,
                    "CrossAttnUpBlock2D, UpBlock2D",
                ));
            }
        }
        if self.heads().len() != n {
            return Err(unsupported(
                F,
                "attention_head_dim",
                &self.attention_head_dim,
                "one value, or one per block",
            ));
        }
        for (c, h) in self.block_out_channels.iter().zip(self.heads()) {
            if h == 0 || c % h != 0 || c % self.norm_num_groups != 0 {
                return Err(unsupported(
                    F,
                    "block_out_channels",
                    &self.block_out_channels,
                    "channels divisible by their head count and by norm_num_groups",
                ));
            }
        }
        match self.class_embed_type.as_deref() {
            None => {}
            Some("projection") if self.projection_class_embeddings_input_dim.is_none() => {
                return Err(unsupported(
                    F,
                    "projection_class_embeddings_input_dim",
                    "null",
                    "an integer (4 for the DidSee task switcher)",
                ));
            }
            Some("projection") => {}
            Some(other) => {
                return Err(unsupported(
                    F,
                    "class_embed_type",
                    other,
                    "null, \"projection\"",
                ))
            }
        }
        if self.act_fn != "silu" {
            return Err(unsupported(F, "act_fn", &self.act_fn, "silu"));
        }
        if let Some(Some(m)) = &self.mid_block_type {
            if m != "UNetMidBlock2DCrossAttn" {
                return Err(unsupported(
                    F,
                    "mid_block_type",
                    m,
                    "UNetMidBlock2DCrossAttn, null (no mid block)",
                ));
            }
        }
        if let Some(a) = &self.addition_embed_type {
            return Err(unsupported(
                F,
                "addition_embed_type",
                a,
                "null (SD2; SDXL is not supported)",
            ));
        }
        if let Some(t) = self.time_embedding_type.as_deref() {
            if t != "positional" {
                return Err(unsupported(F, "time_embedding_type", t, "positional"));
            }
        }
        if let Some(s) = self.resnet_time_scale_shift.as_deref() {
            if s != "default" {
                return Err(unsupported(F, "resnet_time_scale_shift", s, "default"));
            }
        }
        if let Some(t) = &self.transformer_layers_per_block {
            if t.expand(n).iter().any(|&l| l != 1) {
                return Err(unsupported(F, "transformer_layers_per_block", t, "1"));
            }
        }
        if let Some(v) = &self.only_cross_attention {
            let all_false = match v {
                serde_json::Value::Bool(b) => !b,
                serde_json::Value::Array(each) => {
                    each.iter().all(|b| b == &serde_json::Value::Bool(false))
                }
                _ => false,
            };
            if !all_false {
                return Err(unsupported(
                    F,
                    "only_cross_attention",
                    v,
                    "false, or a list of false (one per block)",
                ));
            }
        }
        if self.dual_cross_attention == Some(true) {
            return Err(unsupported(F, "dual_cross_attention", true, "false"));
        }
        if let Some(d) = self.encoder_hid_dim {
            return Err(unsupported(F, "encoder_hid_dim", d, "null"));
        }
        for (field, want) in UNET_FIXED {
            if let Some(v) = self.other.get(*field) {
                let ok = match serde_json::from_str::<serde_json::Value>(want) {
                    Ok(w) => {
                        v == &w || (v.is_number() && w.is_number() && v.as_f64() == w.as_f64())
                    }
                    Err(_) => false,
                };
                if !ok {
                    return Err(crate::ModelError::Unsupported {
                        file: F.into(),
                        field,
                        value: v.to_string(),
                        allowed: "the SD2 default",
                    });
                }
            }
        }
        Ok(())
    }
}

fn default_scaling() -> f64 {
    0.18215
}
fn default_vae_layers() -> usize {
    1
}
fn default_latent() -> usize {
    4
}

/// `vae/config.json` of a diffusers `AutoencoderKL`.
#[derive(Debug, Clone, Deserialize, serde::Serialize)]
pub struct VaeConfig {
    #[serde(default = "three")]
    pub in_channels: usize,
    #[serde(default = "three")]
    pub out_channels: usize,
    pub block_out_channels: Vec<usize>,
    #[serde(default)]
    pub down_block_types: Vec<String>,
    #[serde(default)]
    pub up_block_types: Vec<String>,
    #[serde(default = "default_vae_layers")]
    pub layers_per_block: usize,
    #[serde(default = "default_latent")]
    pub latent_channels: usize,
    #[serde(default = "default_groups")]
    pub norm_num_groups: usize,
    /// SD2 does not write it; the default is SD's 0.18215.
    #[serde(default = "default_scaling")]
    pub scaling_factor: f64,
    #[serde(default = "default_act")]
    pub act_fn: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub use_quant_conv: Option<bool>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub use_post_quant_conv: Option<bool>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mid_block_add_attention: Option<bool>,
}

fn three() -> usize {
    3
}

impl VaeConfig {
    /// Pixels per latent pixel along each side.
    pub fn downsampling_factor(&self) -> usize {
        1 << (self.block_out_channels.len() - 1)
    }

    pub fn check(&self) -> Result<()> {
        const F: &str = "vae/config.json";
        if self.block_out_channels.is_empty() {
            return Err(unsupported(
                F,
                "block_out_channels",
                "[]",
                "at least one block",
            ));
        }
        for t in &self.down_block_types {
            if t != "DownEncoderBlock2D" {
                return Err(unsupported(F, "down_block_types", t, "DownEncoderBlock2D"));
            }
        }
        for t in &self.up_block_types {
            if t != "UpDecoderBlock2D" {
                return Err(unsupported(F, "up_block_types", t, "UpDecoderBlock2D"));
            }
        }
        if self.act_fn != "silu" {
            return Err(unsupported(F, "act_fn", &self.act_fn, "silu"));
        }
        if self.use_quant_conv == Some(false) || self.use_post_quant_conv == Some(false) {
            return Err(unsupported(F, "use_quant_conv", false, "true (SD layout)"));
        }
        if self
            .block_out_channels
            .iter()
            .any(|c| c % self.norm_num_groups != 0)
        {
            return Err(unsupported(
                F,
                "block_out_channels",
                &self.block_out_channels,
                "multiples of norm_num_groups",
            ));
        }
        Ok(())
    }
}

// diffusers' DDIMScheduler defaults.
fn default_train_steps() -> usize {
    1000
}
fn default_beta_start() -> f64 {
    0.0001
}
fn default_beta_end() -> f64 {
    0.02
}
fn default_beta_schedule() -> String {
    "linear".into()
}
fn default_prediction() -> String {
    "epsilon".into()
}
fn default_spacing() -> String {
    "leading".into()
}
fn default_one() -> f64 {
    1.0
}
fn default_threshold_ratio() -> f64 {
    0.995
}

/// `scheduler/scheduler_config.json` (DDIM). An absent key means what it means to diffusers'
/// `DDIMScheduler` (its defaults below, not SD2's values), so a folder gives the same result
/// here and in diffusers.
#[derive(Debug, Clone, Deserialize, serde::Serialize)]
pub struct SchedulerConfig {
    #[serde(default = "default_train_steps")]
    pub num_train_timesteps: usize,
    #[serde(default = "default_beta_start")]
    pub beta_start: f64,
    #[serde(default = "default_beta_end")]
    pub beta_end: f64,
    #[serde(default = "default_beta_schedule")]
    pub beta_schedule: String,
    /// Explicit betas instead of `beta_schedule` (one per training timestep).
    #[serde(default)]
    pub trained_betas: Option<Vec<f64>>,
    #[serde(default = "default_prediction")]
    pub prediction_type: String,
    #[serde(default)]
    pub rescale_betas_zero_snr: bool,
    #[serde(default = "default_spacing")]
    pub timestep_spacing: String,
    #[serde(default)]
    pub steps_offset: usize,
    #[serde(default = "default_true")]
    pub set_alpha_to_one: bool,
    /// Clamp the predicted x0 to [-clip_sample_range, clip_sample_range] at every step
    /// (diffusers' default: true; DidSee folders say false).
    #[serde(default = "default_true")]
    pub clip_sample: bool,
    #[serde(default = "default_one")]
    pub clip_sample_range: f64,
    /// Dynamic thresholding (Imagen): not implemented, so refused when true.
    #[serde(default)]
    pub thresholding: bool,
    #[serde(default = "default_threshold_ratio")]
    pub dynamic_thresholding_ratio: f64,
    #[serde(default = "default_one")]
    pub sample_max_value: f64,
}

impl SchedulerConfig {
    /// A `scheduler_config.json` with every key diffusers' `save_pretrained` writes for a
    /// `DDIMScheduler`: the keys of `value` as they are, absent ones with the value they
    /// already had (the default), so diffusers and this loader read the file the same way
    /// even where their defaults would differ.
    pub fn completed_json(value: &serde_json::Value) -> Result<serde_json::Value> {
        let config: SchedulerConfig = serde_json::from_value(value.clone()).map_err(|e| {
            crate::ModelError::Invalid(format!("scheduler/scheduler_config.json: {e}"))
        })?;
        let mut full = match serde_json::to_value(&config) {
            Ok(serde_json::Value::Object(m)) => m,
            _ => return Err(crate::ModelError::Invalid("scheduler config".into())),
        };
        full.insert("_class_name".into(), "DDIMScheduler".into());
        if let serde_json::Value::Object(given) = value {
            for (k, v) in given {
                full.insert(k.clone(), v.clone());
            }
        }
        Ok(serde_json::Value::Object(full))
    }

    pub fn check(&self) -> Result<()> {
        const F: &str = "scheduler/scheduler_config.json";
        if !matches!(self.beta_schedule.as_str(), "scaled_linear" | "linear") {
            return Err(unsupported(
                F,
                "beta_schedule",
                &self.beta_schedule,
                "scaled_linear, linear",
            ));
        }
        if self.prediction_type != "v_prediction" {
            return Err(unsupported(
                F,
                "prediction_type",
                &self.prediction_type,
                "v_prediction",
            ));
        }
        if !matches!(
            self.timestep_spacing.as_str(),
            "trailing" | "leading" | "linspace"
        ) {
            return Err(unsupported(
                F,
                "timestep_spacing",
                &self.timestep_spacing,
                "trailing, leading, linspace",
            ));
        }
        if self.num_train_timesteps < 2 {
            return Err(unsupported(
                F,
                "num_train_timesteps",
                self.num_train_timesteps,
                ">= 2",
            ));
        }
        if let Some(b) = &self.trained_betas {
            if b.len() != self.num_train_timesteps || b.iter().any(|b| !(0.0..1.0).contains(b)) {
                return Err(unsupported(
                    F,
                    "trained_betas",
                    format!("{} values", b.len()),
                    "null, or one beta in [0, 1) per training timestep",
                ));
            }
        }
        if self.thresholding {
            return Err(unsupported(
                F,
                "thresholding",
                true,
                "false (dynamic thresholding is not implemented)",
            ));
        }
        if self.clip_sample && !(self.clip_sample_range.is_finite() && self.clip_sample_range > 0.0)
        {
            return Err(unsupported(
                F,
                "clip_sample_range",
                self.clip_sample_range,
                "a finite number > 0",
            ));
        }
        Ok(())
    }
}

/// How the target latent z_y is fed at inference (must match training).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum TargetInput {
    /// All zeros (E2E-FT style, deterministic).
    Zeros,
    /// Gaussian noise from a fixed seed.
    Noise,
}

/// What the three channels of the sensor-depth image hold before the VAE encodes it.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum DepthInput {
    /// The hole-filled depth in all three channels (the paper's preprocessing, as Marigold's).
    #[default]
    Replicated,
    /// Filled depth in the first two channels; the third is +1 where the sensor measured the
    /// depth and -1 where the fill invented it. Filling with the nearest valid depth paints a
    /// transparent object's holes with the table behind it, so without this channel the
    /// network cannot see where the sensor failed, and that is where glass and metal are.
    ValidityChannel,
}

impl DepthInput {
    /// The third channel's value at a pixel the sensor measured (`true`) or not.
    pub fn third_channel(self, measured: bool, depth: f32) -> f32 {
        match self {
            Self::Replicated => depth,
            Self::ValidityChannel if measured => 1.0,
            Self::ValidityChannel => -1.0,
        }
    }
}

fn default_range() -> [f32; 2] {
    [0.3, 1.5]
}
fn default_palette() -> Vec<[u8; 3]> {
    vec![[0, 0, 0], [255, 0, 255], [0, 255, 0], [127, 255, 127]]
}
fn default_embedding_file() -> String {
    "empty_prompt_embedding.safetensors".into()
}

/// `didsee.json`: this project's settings that diffusers' files do not hold.
#[derive(Debug, Clone, Deserialize, serde::Serialize)]
pub struct DidSeeConfig {
    /// Run both tasks with the Lotus-style task switcher (class embedding).
    #[serde(default = "default_true")]
    pub task_switcher: bool,
    /// GeoWizard-style joint self-attention across the two halves of the batch.
    #[serde(default = "default_true")]
    pub cross_task_attention: bool,
    #[serde(default = "target_zeros")]
    pub target_input: TargetInput,
    /// How the sensor depth is laid out in the image the VAE encodes (default: replicated).
    #[serde(default, skip_serializing_if = "is_replicated")]
    pub depth_input: DepthInput,
    /// The CLIP embedding of the empty prompt, tensor `empty_prompt_embedding` [1, T, D].
    #[serde(default = "default_embedding_file")]
    pub empty_prompt_embedding: String,
    /// Depth window the model was trained on, metres.
    #[serde(default = "default_range")]
    pub default_range_m: [f32; 2],
    /// Class colours (RGB); class i decodes from the nearest colour.
    #[serde(default = "default_palette")]
    pub palette: Vec<[u8; 3]>,
    /// Pad inputs to a multiple of this many pixels (replicate, cropped back after). Default:
    /// the VAE's downsampling factor, as diffusers pipelines do; a model whose UNet must not
    /// see odd latent sizes (nearest upsampling back to an odd size shifts features by half a
    /// pixel per level) sets the VAE factor times 2^(UNet levels - 1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pad_multiple_px: Option<usize>,
    /// Pixels of replicated border added on every side before the VAE encodes a frame and
    /// cropped after it decodes (a multiple of the VAE's downsampling factor; default 0, as
    /// diffusers pipelines do). A small VAE's convolutions pad with zeros, and its decoder
    /// reproduces depth worse along the image's edges than inside; with a context border
    /// the edges of the frame are interior pixels of what the model sees. A model trained
    /// with a context border must run with it (the trainer reads the same setting).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub context_pad_px: Option<usize>,
    /// Informational: the prompt convention of the stored embedding (2 or 77 tokens).
    #[serde(default)]
    pub empty_prompt_tokens: Option<usize>,
    /// Informational: where the weights came from.
    #[serde(default)]
    pub initialised_from: Option<String>,
}

fn is_replicated(d: &DepthInput) -> bool {
    *d == DepthInput::Replicated
}

fn target_zeros() -> TargetInput {
    TargetInput::Zeros
}

impl Default for DidSeeConfig {
    fn default() -> Self {
        Self {
            task_switcher: true,
            cross_task_attention: true,
            target_input: TargetInput::Zeros,
            depth_input: DepthInput::Replicated,
            empty_prompt_embedding: default_embedding_file(),
            default_range_m: default_range(),
            palette: default_palette(),
            pad_multiple_px: None,
            context_pad_px: None,
            empty_prompt_tokens: None,
            initialised_from: None,
        }
    }
}
