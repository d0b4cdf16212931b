//! flashvla — flow-matching Vision-Language-Action policies on any GPU wgpu reaches.
//!
//! The crate is layered bottom-up:
//! - [`gpu`]: adapter choice, granted features and limits, tensors on the device, one-pass submission.
//! - [`kernels`]: one module per WGSL kernel family. Each module owns a launcher (validates shapes,
//!   builds a [`kernels::Dispatch`]) and a CPU twin in plain f32 that the tests, `flashvla check` and
//!   the benchmarks compare against.
//! - [`check`]: the kernel self-test a user runs on a new GPU.
//!
//! A [`kernels::Dispatch`] is a fully resolved unit of GPU work (pipeline, bind group, grid) that can
//! be encoded any number of times. That is what makes a replayed per-tick step plan possible: wgpu
//! has no reusable command buffers, so the plan keeps its dispatches and re-encodes them each tick.

pub mod bench;
pub mod check;
pub mod error;
pub mod gpu;
pub mod kernels;
pub mod model;
pub mod plan;
pub mod stream;
pub mod util;

pub use error::{Error, Result};
pub use gpu::{DType, Gpu, GpuOptions, Tensor};
