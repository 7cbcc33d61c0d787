//! README.md's Rust block as a program: `tests/daemon.rs` runs it against a daemon and checks
//! that the README still shows exactly the code between the markers.
//!
//!     didsee serve &            # in another terminal
//!     cargo run --example readme -- didsee/depth

use didsee_client::{Client, Frame};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let service = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "didsee/depth".into());
    // README begins
    // One aligned frame: RGB, z16 depth in millimetres, intrinsics in pixels.
    let (rgb, depth_z16) = (vec![0u8; 640 * 480 * 3], vec![800u16; 640 * 480]);
    let (fx, fy, cx, cy) = (615.0, 615.0, 320.0, 240.0);
    let mut client = Client::connect(&service)?;
    let frame = Frame::realsense(640, 480, &rgb, &depth_z16, 0.001)
        .with_intrinsics(fx, fy, cx, cy)
        .with_points();
    let done = client.complete(&frame)?; // copies the answer out
    println!("centre depth {} m", done.depth_m[240 * 640 + 320]);
    // README ends
    Ok(())
}
