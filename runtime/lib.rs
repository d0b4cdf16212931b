//! flashvla — flow-matching Vision-Language-Action policies on any GPU wgpu reaches.
//!
//! The crate is layered bottom-up:
//! - [`gpu`]: adapter choice, granted features and limits, tensors on the device, one-pass submission.
//! - [`kernels`]: one module per WGSL kernel family. Each module owns a launcher (validates shapes,
//!   builds a [`kernels::Dispatch`]) and a CPU twin in plain f32 that the tests, `flashvla check` and
//!   the benchmarks compare against.
//! - [`model`]: typed policy config, canonical checkpoints, precomputed time conditioning, and the
//!   whole policy on the CPU twins (the oracle).
//! - [`plan`]: the GPU step plan — prefill, expert pass and flow step as prebuilt dispatch lists.
//! - [`stream`]: the public API — [`stream::Policy`], [`stream::Streamer`] (FlashVLA streaming:
//!   cold start, steady ticks), the isolated baseline decoder.
//! - [`control`]: the inference worker thread and the async controller (horizon E, delay d).
//! - [`serve`]: the openpi-protocol websocket policy server and a Rust client for it.
//! - [`guard`]: the finiteness and action-bounds check every chunk passes before it leaves.
//! - [`check`] and [`bench`]: the kernel self-test a user runs on a new GPU, and `flashvla bench`.
//!
//! ```
//! # fn main() -> flashvla::Result<()> {
//! use flashvla::model::Observation;
//! use flashvla::stream::{Policy, Step, StreamOptions};
//!
//! let gpu = flashvla::Gpu::from_env()?;
//! let policy = Policy::load_on(&gpu, concat!(env!("CARGO_MANIFEST_DIR"), "/weights/demo"))?;
//! let mut stream = policy.streamer(StreamOptions { seed: 0 })?;
//! let n = policy.config.stream.num_slots;
//! for tick in 0..n + 2 {
//!     let obs = Observation { images: Vec::new(), tokens: vec![5, 17, 42], state: vec![0.1 * tick as f32; 8] };
//!     stream.observe(&obs)?;
//!     match stream.step()? {
//!         // N − 1 cold ticks return the hold action, then every tick returns a chunk.
//!         Step::Hold(chunk) => assert!(tick < n - 1 && chunk.len() == 10),
//!         Step::Chunk(chunk) => assert!(tick >= n - 1 && chunk[0].len() == 7),
//!     }
//! }
//! # Ok(())
//! # }
//! ```
//!
//! A [`kernels::Dispatch`] is a fully resolved unit of GPU work (pipeline, bind group, grid) that can
//! be encoded any number of times. That is what makes a replayed per-tick step plan possible: wgpu
//! has no reusable command buffers, so the plan keeps its dispatches and re-encodes them each tick.

pub mod bench;
pub mod check;
pub mod control;
pub mod error;
pub mod gpu;
pub mod guard;
pub mod kernels;
pub mod model;
pub mod plan;
pub mod predict;
pub mod serve;
pub mod stream;
pub mod util;

pub use error::{Error, Result};
pub use gpu::{DType, Gpu, GpuOptions, Tensor, WeightStorage};
