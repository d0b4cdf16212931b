//! Host heap allocations of a steady streaming tick, counted by a global allocator.
//!
//! flashvla's own per-tick path allocates nothing (level patterns are precomputed, the popped
//! chunk lands in reused buffers, `step_into` writes the caller's slice), but wgpu 30 allocates
//! inside every command encoder, compute pass, submit and `map_async`, and offers no way to reuse
//! them. Until it does, this test pins the count so a regression in our code shows up: the
//! number must not depend on the model's size (dispatch count) beyond wgpu's per-dispatch
//! bookkeeping, and must stay under the bound measured when it was written.

mod common;
use flashvla::model::demo::{smolvla_flashvla_tiny, write_random};
use flashvla::model::Observation;
use flashvla::stream::{Policy, StreamOptions};
use flashvla::DType;
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

struct Counting;
static COUNT: AtomicUsize = AtomicUsize::new(0);
static ON: AtomicBool = AtomicBool::new(false);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        if ON.load(Ordering::Relaxed) {
            COUNT.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        if ON.load(Ordering::Relaxed) {
            COUNT.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.realloc(p, l, n) }
    }
}

#[global_allocator]
static A: Counting = Counting;

fn allocations_per_tick(cfg: &flashvla::model::config::PolicyConfig, name: &str) -> (f64, usize) {
    let dir = std::env::temp_dir().join(format!("flashvla-alloc-{name}-{}", std::process::id()));
    write_random(&dir, cfg, 1, DType::F32).unwrap();
    let p = Policy::load_on(common::gpu(), &dir).unwrap();
    let mut s = p.streamer(StreamOptions::default()).unwrap();
    let obs = Observation {
        images: Vec::new(),
        tokens: vec![1, 2, 3],
        state: vec![0.0; cfg.state_dim],
    };
    s.observe(&obs).unwrap();
    let mut out = vec![0.0; cfg.stream.chunk_size * cfg.action_dim];
    for _ in 0..6 {
        s.step_into(&mut out).unwrap();
    }
    let ticks = 20;
    COUNT.store(0, Ordering::SeqCst);
    ON.store(true, Ordering::SeqCst);
    for _ in 0..ticks {
        assert!(s.step_into(&mut out).unwrap());
    }
    ON.store(false, Ordering::SeqCst);
    (
        COUNT.load(Ordering::SeqCst) as f64 / ticks as f64,
        s.dispatches_per_tick(),
    )
}

#[test]
fn steady_tick_allocations_are_bounded() {
    let small = smolvla_flashvla_tiny();
    let mut deep = small.clone();
    deep.vlm.depth = 8;
    deep.expert.depth = 8;
    let (a_small, d_small) = allocations_per_tick(&small, "small");
    let (a_deep, d_deep) = allocations_per_tick(&deep, "deep");
    eprintln!(
        "allocations per steady tick: {a_small} for {d_small} dispatches, {a_deep} for {d_deep}"
    );
    assert!(d_deep > d_small);
    // Measured at 149 for 38 dispatches when written (wgpu-core's encoder, pass, submit, map).
    assert!(a_small <= 200.0, "{a_small} allocations per tick");
    // At most ~3 per extra dispatch (wgpu's per-command tracking), nothing per tick of ours.
    assert!(
        a_deep - a_small <= 3.0 * (d_deep - d_small) as f64,
        "{a_small} -> {a_deep}"
    );
}
