//! Shared by the GPU integration tests. There is deliberately no "skip when no adapter" path:
//! a machine without an adapter fails these tests (CI installs lavapipe).

#![allow(dead_code)]

pub mod parity;

use flashvla::Gpu;
use std::sync::{Arc, OnceLock};

/// The adapter under test, opened once per test binary. Panics (fails the test) when none exists.
pub fn gpu() -> &'static Arc<Gpu> {
    static GPU: OnceLock<Arc<Gpu>> = OnceLock::new();
    GPU.get_or_init(|| match Gpu::from_env() {
        Ok(g) => {
            eprintln!("adapter: {}", g.describe());
            Arc::new(g)
        }
        Err(e) => panic!("GPU tests need an adapter and never pass by skipping: {e}"),
    })
}

/// Tolerances, stated once: f32 storage, and 16-bit weight storage compared with an f32 reference.
pub const F32_TOL: f32 = 1e-4;
pub const HALF_TOL: f32 = 1e-2;
