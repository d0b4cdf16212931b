//! A dora-rs node that runs a flashvla policy: camera frames (`image`, u8 HWC with `height` and
//! `width` metadata parameters), the task (`task`, a string) and the robot state (`state`, f32)
//! come in as inputs; every `state` input ticks the streamer and sends the chunk out as
//! `actions` (f32, `[chunk, action_dim]` row-major).
//!
//! ```yaml
//! nodes:
//!   - id: policy
//!     path: target/release/examples/dora_node
//!     args: tests/fixtures/lerobot/smolvla_flashvla_tiny
//!     inputs: { image: camera/image, task: ui/task, state: robot/state }
//!     outputs: [actions]
//! ```
//!
//! Built with `cargo build --example dora_node --features dora`; it runs under `dora run`.

use dora_node_api::{dora_core::config::DataId, into_vec, DoraNode, Event, MetadataParameters};
use dora_node_api::{get_integer_param, Parameter};
use flashvla::prelude::*;

// `std::result::Result`: the prelude brings flashvla's one-parameter `Result` alias.
fn main() -> std::result::Result<(), Box<dyn std::error::Error>> {
    let dir = std::env::args()
        .nth(1)
        .ok_or("usage: dora_node CHECKPOINT_DIR")?;
    let policy = Policy::load(&dir)?;
    let pre = policy.preprocessor(None)?;
    let camera = pre.cameras().first().cloned();
    let mut stream = policy.streamer(StreamOptions::default())?;
    let (mut node, mut events) = DoraNode::init_from_env()?;
    let mut image: Option<(usize, usize, Vec<u8>)> = None;
    let mut task = String::from("do the task");
    let actions = DataId::from("actions".to_string());
    while let Some(event) = events.recv() {
        let Event::Input { id, metadata, data } = event else {
            continue;
        };
        match id.as_str() {
            "image" => {
                let p = &metadata.parameters;
                let dim = |k: &str| get_integer_param(p, k).map(|v| v as usize);
                if let (Some(h), Some(w)) = (dim("height"), dim("width")) {
                    image = Some((h, w, into_vec::<u8>(&data)?));
                }
            }
            "task" => task = String::try_from(&data)?,
            "state" => {
                let state = into_vec::<f32>(&data)?;
                let frames: Vec<(&str, Frame)> = match (&camera, &image) {
                    (Some(cam), Some((h, w, bytes))) => vec![(
                        cam.as_str(),
                        Frame::U8Hwc {
                            height: *h,
                            width: *w,
                            data: bytes,
                        },
                    )],
                    _ => Vec::new(),
                };
                stream.observe(&pre.observation(frames, &task, &state)?)?;
                let chunk = stream.step()?;
                let mut params = MetadataParameters::default();
                params.insert("hold".into(), Parameter::Bool(chunk.is_hold()));
                node.send_output(actions.clone(), params, chunk.actions().concat())?;
            }
            _ => {}
        }
    }
    Ok(())
}
