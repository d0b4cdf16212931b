//! Shared by the GPU integration tests. There is deliberately no "skip when no adapter" path:
//! a machine without an adapter fails these tests (CI installs lavapipe).

#![allow(dead_code)]

pub mod parity;

use flashvla::gpu::KernelKnobs;
use flashvla::{Gpu, GpuOptions};
use std::collections::HashMap;
use std::sync::{Arc, Mutex, OnceLock};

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

/// A device like [`gpu`] (the same options from the environment) with kernel knobs changed by
/// `knobs`: a variant the launchers would not pick on this adapter, to test it against the twin.
/// Opened once per `key` and test binary.
pub fn gpu_with(key: &'static str, knobs: impl FnOnce(&mut KernelKnobs)) -> Arc<Gpu> {
    static GPUS: OnceLock<Mutex<HashMap<&'static str, Arc<Gpu>>>> = OnceLock::new();
    let mut gpus = GPUS.get_or_init(Mutex::default).lock().unwrap();
    let g = gpus.entry(key).or_insert_with(|| {
        let mut opts = GpuOptions::from_env().expect("device options from the environment");
        knobs(&mut opts.kernels);
        Arc::new(Gpu::new(&opts).unwrap_or_else(|e| panic!("GPU tests need an adapter: {e}")))
    });
    Arc::clone(g)
}

/// Tolerances, stated once: f32 storage, and 16-bit weight storage compared with an f32 reference.
pub const F32_TOL: f32 = 1e-4;
pub const HALF_TOL: f32 = 1e-2;
