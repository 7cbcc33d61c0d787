//! Zero-copy client: write a camera frame straight into the loaned shared-memory request and
//! read the completed depth in place.
//!
//!     didsee serve &            # in another terminal
//!     cargo run --example zero_copy -- didsee/depth

use didsee_client::proto::DepthEncoding;
use didsee_client::Client;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let service = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "didsee/depth".into());
    let (w, h) = (640u32, 480u32);
    let mut client = Client::connect(&service)?;
    for frame in 0..5u16 {
        let mut loan = client.loan(w, h, DepthEncoding::U16Scaled)?;
        {
            let header = loan.header_mut();
            header.depth_scale_m_per_unit = 0.001; // RealSense D400: millimetres
            header.set_intrinsics(615.0, 615.0, 320.0, 240.0);
        }
        // A camera callback would write its buffers here instead.
        for (i, px) in loan.color_mut().chunks_exact_mut(3).enumerate() {
            px.copy_from_slice(&[(i % 255) as u8, 90, 160]);
        }
        let depth = loan
            .depth_u16_mut()
            .ok_or("depth section is not 2-byte aligned")?;
        for (i, d) in depth.iter_mut().enumerate() {
            // A "glass" hole in the middle of an 0.8 m plane.
            let (x, y) = (i as u32 % w, i as u32 / w);
            let hole = (280..360).contains(&x) && (200..280).contains(&y);
            *d = if hole { 0 } else { 800 + frame };
        }
        let answer = loan.send()?.wait()?;
        let view = answer.view()?;
        let centre = view.depth_m[(h / 2 * w + w / 2) as usize];
        let t = answer.header().timings;
        println!(
            "frame {frame}: centre {centre:.3} m; round trip {:?} (daemon: preprocess {} us, model {} us, postprocess {} us)",
            answer.round_trip(),
            t.preprocess_us,
            t.model_us,
            t.postprocess_us
        );
    }
    Ok(())
}
