//! The awaited API the browser build runs on (web/), checked natively on the same adapter:
//! `Gpu::request`, `Streamer::step_async`, `Gpu::read_async` and `Policy::from_bytes` must compute
//! exactly what their blocking, file-based counterparts compute.

mod common;
use flashvla::model::demo::{smolvla_flashvla_tiny, write_random};
use flashvla::model::Observation;
use flashvla::{DType, Device, Gpu, GpuOptions, Policy, StreamOptions};
use std::sync::Arc;

fn demo_dir() -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("weights/demo")
}

fn obs(p: &Policy, k: usize) -> Observation {
    let cfg = p.config();
    Observation {
        images: Vec::new(),
        tokens: (0..7u32)
            .map(|i| (3 * i + k as u32) % cfg.vocab_size as u32)
            .collect(),
        state: (0..cfg.state_dim).map(|i| 0.1 * (i + k) as f32).collect(),
    }
}

#[test]
fn step_async_is_step() {
    let dir = std::env::temp_dir().join(format!("flashvla-awaited-{}", std::process::id()));
    write_random(&dir, &smolvla_flashvla_tiny(), 4, DType::F32).unwrap();
    let p = Policy::load_on(common::gpu(), &dir).unwrap();
    let (mut a, mut b) = (
        p.streamer(StreamOptions { seed: 9 }).unwrap(),
        p.streamer(StreamOptions { seed: 9 }).unwrap(),
    );
    // On wgpu re-encoding (the browser's tick runner) and on the native replay alike.
    for native in [false, true] {
        a.set_native_replay(native);
        b.set_native_replay(native);
        a.reset().unwrap();
        b.reset().unwrap();
        for k in 0..2 * p.config().stream.num_slots {
            let o = obs(&p, k);
            a.observe(&o).unwrap();
            b.observe(&o).unwrap();
            let (x, y) = (
                a.step().unwrap(),
                pollster::block_on(b.step_async()).unwrap(),
            );
            assert_eq!(x, y, "tick {k} (native replay allowed: {native})");
            assert_eq!(a.buffer().unwrap(), b.buffer().unwrap(), "tick {k}");
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn an_awaited_device_and_readback_match_the_blocking_ones() {
    let gpu = Arc::new(pollster::block_on(Gpu::request(&GpuOptions::from_env().unwrap())).unwrap());
    assert_eq!(
        gpu.info().name,
        common::gpu().info().name,
        "the same adapter choice"
    );
    let data: Vec<f32> = (0..1000).map(|i| (i as f32 * 0.37).sin()).collect();
    let t = gpu.upload(&data, &[10, 100]).unwrap();
    assert_eq!(pollster::block_on(gpu.read_async(&t)).unwrap(), data);
    assert_eq!(gpu.read(&t).unwrap(), data);
    // A policy on the awaited device streams as on the blocking one.
    let (p, q) = (
        Policy::load_on(&gpu, demo_dir()).unwrap(),
        Policy::load_on(common::gpu(), demo_dir()).unwrap(),
    );
    let (mut a, mut b) = (
        p.streamer(StreamOptions::default()).unwrap(),
        q.streamer(StreamOptions::default()).unwrap(),
    );
    for k in 0..6 {
        a.observe(&obs(&p, k)).unwrap();
        b.observe(&obs(&q, k)).unwrap();
        assert_eq!(
            pollster::block_on(a.step_async()).unwrap(),
            b.step().unwrap(),
            "tick {k}"
        );
    }
}

#[test]
fn a_policy_from_bytes_is_the_policy_from_its_directory() {
    let dir = demo_dir();
    let config = std::fs::read_to_string(dir.join("config.json")).unwrap();
    let weights = std::fs::read(dir.join("model.safetensors")).unwrap();
    for device in [Device::CpuTwins, Device::Gpu(Arc::clone(common::gpu()))] {
        let p = Policy::from_bytes(config.clone(), weights.clone())
            .device(device.clone())
            .load()
            .unwrap();
        let q = Policy::builder(&dir).device(device).load().unwrap();
        assert!(p.source_dir().is_none(), "bytes have no directory");
        let (mut a, mut b) = (
            p.streamer(StreamOptions { seed: 2 }).unwrap(),
            q.streamer(StreamOptions { seed: 2 }).unwrap(),
        );
        for k in 0..5 {
            a.observe(&obs(&p, k)).unwrap();
            b.observe(&obs(&q, k)).unwrap();
            assert_eq!(a.step().unwrap(), b.step().unwrap(), "tick {k}");
        }
    }
}

#[test]
fn bad_bytes_are_clear_errors() {
    let dir = demo_dir();
    let config = std::fs::read_to_string(dir.join("config.json")).unwrap();
    let weights = std::fs::read(dir.join("model.safetensors")).unwrap();
    let err = |c: &str, w: Vec<u8>| {
        Policy::from_bytes(c, w)
            .device(Device::CpuTwins)
            .load()
            .err()
            .expect("refused")
            .to_string()
    };
    let e = err(&config, weights[..weights.len() / 2].to_vec());
    assert!(e.contains("truncated"), "{e}");
    let e = err(&config, b"\x08\0\0\0\0\0\0\0{}".to_vec());
    assert!(e.contains("model.safetensors"), "{e}");
    let e = err("{\"family\": ", weights.clone());
    assert!(e.contains("config.json") && e.contains("JSON"), "{e}");
    let e = err(r#"{"type": "smolvla"}"#, weights.clone());
    assert!(e.contains("canonical") && e.contains("directory"), "{e}");
    let e = err(r#"{"action_horizon": 50}"#, weights);
    assert!(e.contains("canonical"), "{e}");
}
