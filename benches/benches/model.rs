//! The model's CPU kernels at the sizes the embedded model runs them, and whole predictions of
//! the embedded model. `cargo bench -p didsee-benches --bench model`.

use candle_core::{Device, Tensor};
use candle_nn::Conv2dConfig;
use criterion::{black_box, criterion_group, criterion_main, BenchmarkId, Criterion};
use didsee_model::flash_attention::flash_attention;
use didsee_model::kernels::{conv2d, softmax_rows, ConvShape};
use didsee_model::layers::Conv2d;
use didsee_model::{DidSee, FrameInput, LoadOptions};

/// Deterministic values in [-1, 1].
fn values(len: usize) -> Vec<f32> {
    (0..len)
        .map(|i| ((i * 7919) % 2001) as f32 / 1000.0 - 1.0)
        .collect()
}

fn kernels(c: &mut Criterion) {
    let mut group = c.benchmark_group("kernels");
    // The autoencoder's full-resolution 3x3 convolutions (4 and 8 channels) at 640x480.
    for (channels, w, h) in [(4, 640, 480), (8, 320, 240)] {
        let s = ConvShape {
            batch: 1,
            cin: channels,
            cout: channels,
            height: h,
            width: w,
            kernel: 3,
            stride: 1,
            padding: 1,
        };
        let x = values(channels * w * h);
        let weight = values(channels * channels * 9);
        group.bench_function(
            BenchmarkId::new("conv2d_3x3", format!("{channels}ch_{w}x{h}")),
            |b| b.iter(|| conv2d(black_box(&x), &weight, None, s)),
        );
    }
    // SD2-size layers: the autoencoder's 128 channels at 320x240 and 256 at 1/2 of it (on a
    // CPU with AVX2 and without AVX-512: the wide tile and Winograd), and the UNet's 320
    // channels at 1/8 of a 640x480 frame.
    group.sample_size(10);
    for (channels, w, h) in [(128, 320, 240), (256, 160, 120), (320, 80, 60)] {
        let layer = Conv2d::new(
            Tensor::from_vec(
                values(channels * channels * 9),
                (channels, channels, 3, 3),
                &Device::Cpu,
            )
            .expect("weight"),
            Some(Tensor::from_vec(values(channels), channels, &Device::Cpu).expect("bias")),
            Conv2dConfig {
                padding: 1,
                ..Default::default()
            },
        );
        let x = Tensor::from_vec(values(channels * w * h), (1, channels, h, w), &Device::Cpu)
            .expect("input");
        group.bench_function(
            BenchmarkId::new("conv2d_3x3_layer", format!("{channels}ch_{w}x{h}")),
            |b| b.iter(|| layer.forward(black_box(&x))),
        );
    }
    // Cross-task attention at 1/16 of a 640x480 frame: 2 samples x 4 heads, 1200 queries,
    // 2400 keys, 16 values per head.
    let (pairs, n, m, d) = (8, 1200, 2400, 16);
    let (q, k, v) = (
        values(pairs * n * d),
        values(pairs * m * d),
        values(pairs * m * d),
    );
    group.sample_size(20);
    group.bench_function("flash_attention/8x1200x2400x16", |b| {
        b.iter(|| flash_attention(black_box(&q), &k, &v, (pairs, pairs), (n, m, d), 0.25))
    });
    // The softmax of the same scores as one matrix (the training route's size).
    let scores = values(pairs * n * m);
    group.bench_function("softmax_rows/9600x2400", |b| {
        b.iter(|| softmax_rows(black_box(&scores), m, 0.25))
    });
    group.finish();
}

fn pipeline(c: &mut Criterion) {
    let Ok(model) = DidSee::load_from(
        didsee_backends::embedded::source(),
        &Device::Cpu,
        &LoadOptions::default(),
        None,
    ) else {
        eprintln!("the embedded model did not load: pipeline benchmarks skipped");
        return;
    };
    let mut group = c.benchmark_group("pipeline");
    group.sample_size(10);
    for (w, h) in [(320, 240), (640, 480)] {
        let rgb: Vec<u8> = (0..w * h * 3).map(|i| (i % 251) as u8).collect();
        let depth: Vec<f32> = (0..w * h)
            .map(|i| 0.5 + (i % 640) as f32 / 1000.0)
            .collect();
        let frame = FrameInput {
            width: w,
            height: h,
            rgb: &rgb,
            depth_m: &depth,
            measured: None,
            range_m: [0.3, 1.5],
        };
        for semantic in [false, true] {
            let name = if semantic {
                "embedded_semantic"
            } else {
                "embedded"
            };
            group.bench_function(BenchmarkId::new(name, format!("{w}x{h}")), |b| {
                b.iter(|| model.predict(black_box(std::slice::from_ref(&frame)), semantic))
            });
        }
    }
    group.finish();
}

criterion_group!(benches, kernels, pipeline);
criterion_main!(benches);
