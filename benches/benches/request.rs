//! The CPU work of one request outside the model: raw depth to metres and classical hole
//! filling, at the frame sizes robots send. `cargo bench -p didsee-benches`.

use criterion::{black_box, criterion_group, criterion_main, BenchmarkId, Criterion};
use didsee_backends::fill::{depth_to_metres, fill_missing_depth, FillMethod};
use didsee_proto::{DepthRange, DepthView};

/// A RealSense-like frame: a colour gradient and millimetre depth with 1 pixel in 17 missing.
fn frame(width: usize, height: usize) -> (Vec<u8>, Vec<u16>) {
    let n = width * height;
    let rgb = (0..n * 3).map(|i| (i % 251) as u8).collect();
    let depth = (0..n)
        .map(|i| {
            if i % 17 == 0 {
                0
            } else {
                500 + (i % 1000) as u16
            }
        })
        .collect();
    (rgb, depth)
}

fn per_request(c: &mut Criterion) {
    let mut group = c.benchmark_group("request");
    for (w, h) in [(320, 240), (640, 480)] {
        let (rgb, units) = frame(w, h);
        let view = DepthView::U16 {
            units: std::borrow::Cow::Borrowed(&units[..]),
            scale_m_per_unit: 0.001,
        };
        let range = DepthRange::new(0.3, 1.5).ok();
        let mut metres = Vec::new();
        group.bench_function(
            BenchmarkId::new("depth_to_metres", format!("{w}x{h}")),
            |b| b.iter(|| depth_to_metres(black_box(&view), range, &mut metres)),
        );
        depth_to_metres(&view, range, &mut metres);
        for (name, method) in [
            ("fill_nearest", FillMethod::Nearest),
            ("fill_guided", FillMethod::DEFAULT_GUIDED),
        ] {
            group.bench_function(BenchmarkId::new(name, format!("{w}x{h}")), |b| {
                b.iter_batched_ref(
                    || metres.clone(),
                    |d| fill_missing_depth(d, &rgb, w, h, method),
                    criterion::BatchSize::LargeInput,
                )
            });
        }
    }
    group.finish();
}

criterion_group!(benches, per_request);
criterion_main!(benches);
