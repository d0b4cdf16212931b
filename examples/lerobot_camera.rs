//! Load a LeRobot-layout checkpoint, feed a camera frame and a task, pop a chunk: the README's
//! example on the tiny SmolVLA-FlashVLA fixture the tests ship (`--cpu` for the CPU twins).
//!
//! `cargo run --example lerobot_camera [-- CHECKPOINT_DIR] [--cpu]`

use flashvla::prelude::*;

fn main() -> flashvla::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let dir = args
        .iter()
        .find(|a| !a.starts_with("--"))
        .cloned()
        .unwrap_or_else(|| {
            concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/tests/fixtures/lerobot/smolvla_flashvla_tiny"
            )
            .into()
        });
    let device = if args.iter().any(|a| a == "--cpu") {
        Device::CpuTwins
    } else {
        Device::Auto
    };

    let policy = Policy::builder(&dir).device(device).load()?;
    let pre = policy.preprocessor(None)?; // LeRobot's image prep, prompt format and tokenizer
    let mut stream = policy.streamer(StreamOptions::default())?;
    let frame = vec![96u8; 480 * 640 * 3]; // an HWC camera frame, any size
    let state = vec![0.0; policy.config().state_dim];
    for tick in 0..policy.config().stream.num_slots + 1 {
        let top = Frame::U8Hwc {
            height: 480,
            width: 640,
            data: &frame,
        };
        stream.observe(&pre.observation([("top", top)], "pick up the cube", &state)?)?;
        match stream.step()? {
            Step::Hold(_) => println!("tick {tick}: cold start, holding"),
            Step::Chunk(chunk) => {
                println!("tick {tick}: {} actions, first {:?}", chunk.len(), chunk[0])
            }
        }
    }
    Ok(())
}
