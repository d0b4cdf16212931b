//! Host heap allocations of a steady streaming tick, counted by a global allocator.
//!
//! On Vulkan a tick is replayed from command buffers recorded once (`gpu::native`): its inputs
//! are copied into mapped memory, one `vkQueueSubmit`, one fence wait, the popped chunk copied
//! out of mapped memory into the caller's slice — **zero** allocations, asserted here. flashvla's
//! own per-tick path allocates nothing either way (level patterns are precomputed, `step_into`
//! writes the caller's slice); the wgpu fallback (Metal, DX12, GL) allocates inside wgpu's
//! command encoder, compute pass, submit and `map_async`, and that count is pinned so it cannot
//! grow with anything of ours.

mod common;
use flashvla::model::demo::{smolvla_flashvla_tiny, write_random};
use flashvla::model::Observation;
use flashvla::DType;
use flashvla::{Gpu, Policy, StreamOptions};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::Arc;

struct Counting;
thread_local! {
    static COUNT: Cell<usize> = const { Cell::new(0) };
    // Counting is per thread: the tests run in parallel, and a tick runs on its caller's thread
    // (wgpu has no worker threads; lavapipe's are C and never reach this allocator).
    static ON: Cell<bool> = const { Cell::new(false) };
}

fn count_one() {
    if ON.try_with(Cell::get).unwrap_or(false) {
        let _ = COUNT.try_with(|c| c.set(c.get() + 1));
    }
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        count_one();
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        count_one();
        unsafe { System.realloc(p, l, n) }
    }
}

#[global_allocator]
static A: Counting = Counting;

fn allocations_per_tick(
    gpu: &Arc<Gpu>,
    cfg: &flashvla::model::config::PolicyConfig,
    name: &str,
    native: bool,
) -> (f64, usize) {
    let dir = std::env::temp_dir().join(format!("flashvla-alloc-{name}-{}", std::process::id()));
    write_random(&dir, cfg, 1, DType::F32).unwrap();
    let p = Policy::load_on(gpu, &dir).unwrap();
    let mut s = p.streamer(StreamOptions::default()).unwrap();
    s.set_native_replay(native);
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
    ON.set(true);
    let before = COUNT.get();
    for _ in 0..ticks {
        assert!(s.step_into(&mut out).unwrap());
    }
    ON.set(false);
    let counted = COUNT.get() - before;
    let want = if native { "vulkan-native" } else { "wgpu" };
    assert_eq!(s.replay(), Some(want), "{name}");
    (counted as f64 / ticks as f64, s.dispatches_per_tick())
}

fn configs() -> [flashvla::model::config::PolicyConfig; 2] {
    let small = smolvla_flashvla_tiny();
    let mut deep = small.clone();
    deep.vlm.depth = 8;
    deep.expert.depth = 8;
    [small, deep]
}

#[test]
fn a_replayed_steady_tick_allocates_nothing() {
    // A device of its own: a replayed tick that finds uploads another user of its device left
    // queued flushes them through wgpu first (`Gpu::flush_queued_writes`), and that allocates.
    // On the shared test device the parallel wgpu-path test's uploads made this count 1.8 per
    // tick now and then; the guarantee is about the tick, so it is measured alone.
    let gpu = common::gpu_with("alloc-native-alone", |_| {});
    // CI runs on lavapipe, a Vulkan device: the native replay must be what runs there.
    assert_eq!(
        gpu.info().backend,
        wgpu::Backend::Vulkan,
        "this test needs a Vulkan adapter (set FLASHVLA_BACKEND=vulkan)"
    );
    let [small, deep] = configs();
    let (a_small, d_small) = allocations_per_tick(&gpu, &small, "native-small", true);
    let (a_deep, d_deep) = allocations_per_tick(&gpu, &deep, "native-deep", true);
    eprintln!("native replay: {a_small} allocations per tick for {d_small} dispatches, {a_deep} for {d_deep}");
    assert_eq!(a_small, 0.0);
    assert_eq!(a_deep, 0.0);
}

#[test]
fn wgpu_path_allocations_are_bounded() {
    let [small, deep] = configs();
    let gpu = common::gpu();
    let (a_small, d_small) = allocations_per_tick(gpu, &small, "small", false);
    let (a_deep, d_deep) = allocations_per_tick(gpu, &deep, "deep", false);
    eprintln!(
        "wgpu path: allocations per steady tick: {a_small} for {d_small} dispatches, {a_deep} for {d_deep}"
    );
    assert!(d_deep > d_small);
    // wgpu-core's encoder, pass, submit and map, plus its per-dispatch tracking: measured at 149
    // for 38 dispatches with buffer weights, and with texture weights and x staging (its texture
    // tracking allocates per use) 243 for 57 in a release build, 283 in a debug one.
    assert!(
        a_small <= 150.0 + 3.0 * d_small as f64,
        "{a_small} allocations per tick for {d_small} dispatches"
    );
    // About 3 per extra dispatch (2.9 measured), nothing per tick of ours.
    assert!(
        a_deep - a_small <= 3.5 * (d_deep - d_small) as f64,
        "{a_small} -> {a_deep}"
    );
}
