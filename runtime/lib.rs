//! flashvla — flow-matching Vision-Language-Action policies (SmolVLA, π0.5 and their FlashVLA
//! streaming fine-tunes) on any GPU wgpu reaches, with hand-written WGSL kernels.
//!
//! Load a LeRobot checkpoint, feed a camera frame and a task, pop a chunk:
//!
//! ```
//! use flashvla::prelude::*;
//! # fn main() -> flashvla::Result<()> {
//! # let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/lerobot/smolvla_flashvla_tiny");
//! let policy = Policy::builder(dir).device(Device::CpuTwins).load()?;
//! let pre = policy.preprocessor(None)?;
//! let mut stream = policy.streamer(StreamOptions::default())?;
//! let frame = vec![128u8; 48 * 64 * 3];
//! let camera = Frame::U8Hwc { height: 48, width: 64, data: &frame };
//! let state = vec![0.0; policy.config().state_dim];
//! let obs = pre.observation([("top", camera)], "pick up the cube", &state)?;
//! stream.observe(&obs)?;
//! let step = stream.step()?; // the cold start holds N − 1 ticks, then a chunk every tick
//! # let _ = step;
//! # Ok(())
//! # }
//! ```
//!
//! The crate is layered bottom-up, without cycles:
//! - [`gpu`]: adapter choice and typed options, tensors on the device, the pipeline cache keyed
//!   by shader family, dispatches, one-pass submission, the native Vulkan replay.
//! - `kernels`: one module per WGSL kernel family, each a launcher and its CPU twin.
//! - [`weights`]: checkpoints in every supported layout, the schema, typed per-layer weights.
//! - [`model`]: the config, and the forward pass written once against an ops interface, run
//!   eagerly on the CPU twins or recorded into the GPU step plan (`plan`).
//! - [`preprocess`]: camera frames, a task string and a raw state → an [`Observation`].
//! - [`Policy`], [`Streamer`], [`IsolatedDecoder`]: the owned public API.
//! - [`fsio`]: the one way files a checkpoint or a flag names are read (regular files only,
//!   bounded), and the one way outputs are written (never replacing a device or a FIFO).
//! - [`guard`]: the finiteness and action-bounds check every chunk passes before it leaves.
//! - [`control`]: the inference worker thread and the async controller (horizon E, delay d).
//! - `serve` (feature `serve`): the openpi-protocol websocket policy server and a client.
//! - [`profile`]: per-dispatch profiles of a policy's passes ([`Streamer::profile`]).
//! - [`check`] and [`bench`]: the kernel self-test a user runs on a new GPU, and `flashvla bench`.

#![warn(missing_docs)]

#[doc(hidden)]
pub mod bench;
#[doc(hidden)]
pub mod check;
pub mod config;
pub mod control;
pub mod error;
pub mod families;
pub mod floats;
pub mod fsio;
pub mod gpu;
pub mod guard;
#[doc(hidden)]
pub mod kernels;
pub mod model;
#[doc(hidden)]
pub mod plan;
pub mod predict;
pub mod preprocess;
pub mod profile;
#[cfg(feature = "serve")]
pub mod serve;
mod stream;
#[cfg(not(target_arch = "wasm32"))]
pub mod tune;
#[doc(hidden)]
pub mod util;
pub mod weights;

pub use error::{Error, Result};
pub use gpu::{DType, Gpu, GpuOptions, SharedTile, Tensor, WeightStorage};
pub use model::{DecodeMode, Observation};
pub use preprocess::{Frame, Preprocessor};
pub use profile::{Profile, ProfileOptions};
pub use stream::{
    Backend, Chunk, Device, IsolatedDecoder, LoadProgress, PendingStep, Policy, PolicyBuilder,
    Step, StreamOptions, Streamer,
};

/// What an application needs to run a policy.
pub mod prelude {
    pub use crate::control::worker::{PolicyWorker, WorkerOptions};
    pub use crate::control::{ControlOptions, Controller};
    pub use crate::{
        Backend, DecodeMode, Device, Error, Frame, Gpu, GpuOptions, Observation, Policy,
        Preprocessor, Result, Step, StreamOptions, Streamer,
    };
}
