//! The trained Meta-World policies flashvla ships (`weights/metaworld-*`, made by `train/`) against
//! PyTorch on a real Meta-World observation (`train/export.py` writes the fixtures):
//! - the stock SmolVLAs' isolated chunks (the easy one and the hard protocol's) equal LeRobot's
//!   `predict_action_chunk` with the same noise;
//! - the FlashVLA fine-tune's stream, and the no-causal ablation's, equal the reference stream whose
//!   every tick is the training model's packed forward (the tick's buffer in the config of its
//!   cold-start call), on the CPU twins and on the GPU.

mod common;
use common::parity::{check_isolated, check_streaming};
use flashvla::weights::Checkpoint;
use flashvla::Policy;
use std::path::PathBuf;

fn checkpoint(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("weights")
        .join(name)
}

fn fixtures(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/metaworld")
        .join(name)
}

/// The shipped checkpoints load as-is with Meta-World's dims: the 39-number state, 4 actions, the
/// corner camera; the FlashVLA ones stream with the mask they were trained with.
#[test]
fn shipped_checkpoints_have_meta_worlds_dims_and_their_masks() {
    for (name, streaming, causal) in [
        ("metaworld-stock", false, true),
        ("metaworld-flashvla", true, true),
        ("metaworld-nocausal", true, false),
        ("metaworld-hard-stock", false, true),
        ("metaworld-hard-flashvla", true, true),
        ("metaworld-hard-nocausal", true, false),
    ] {
        let ck = Checkpoint::open(checkpoint(name)).unwrap();
        let c = &ck.config;
        assert_eq!((c.state_dim, c.action_dim), (39, 4), "{name}");
        assert_eq!(
            c.cameras,
            vec!["observation.images.corner".to_string()],
            "{name}"
        );
        assert_eq!(c.streaming, streaming, "{name}");
        if streaming {
            assert_eq!(c.stream.chunk_causal, causal, "{name}");
        }
    }
}

#[test]
fn stock_chunk_equals_lerobot_on_the_cpu_twins() {
    let p = Policy::load_cpu(checkpoint("metaworld-stock")).unwrap();
    check_isolated(&p, &fixtures("metaworld-stock"), 1e-4);
}

#[test]
fn stock_chunk_equals_lerobot_on_the_gpu() {
    let p = Policy::load_on(common::gpu(), checkpoint("metaworld-stock")).unwrap();
    check_isolated(&p, &fixtures("metaworld-stock"), 1e-4);
}

/// `name`'s stream against the training forward, on the CPU twins and on the GPU.
fn stream_on_both_backends(name: &str) {
    let cpu = Policy::load_cpu(checkpoint(name)).unwrap();
    let gpu = Policy::load_on(common::gpu(), checkpoint(name)).unwrap();
    for p in [cpu, gpu] {
        check_streaming(&p, &fixtures(name), 1e-4);
    }
}

/// The hard protocol's FlashVLA fine-tune: its stream against the training forward.
#[test]
fn hard_flashvla_stream_equals_the_training_forward_on_the_cpu_twins_and_the_gpu() {
    stream_on_both_backends("metaworld-hard-flashvla");
}

/// The hard protocol's no-causal ablation: its block-diagonal stream against the training forward.
#[test]
fn hard_nocausal_stream_equals_the_training_forward_on_the_cpu_twins_and_the_gpu() {
    stream_on_both_backends("metaworld-hard-nocausal");
}

/// The hard protocol's stock checkpoint (eval/configs/hard.json), 32-action chunks.
#[test]
fn hard_stock_chunk_equals_lerobot_on_the_cpu_twins_and_the_gpu() {
    let p = Policy::load_cpu(checkpoint("metaworld-hard-stock")).unwrap();
    assert_eq!(p.config().isolated.chunk_size, 32);
    check_isolated(&p, &fixtures("metaworld-hard-stock"), 1e-4);
    let p = Policy::load_on(common::gpu(), checkpoint("metaworld-hard-stock")).unwrap();
    check_isolated(&p, &fixtures("metaworld-hard-stock"), 1e-4);
}

#[test]
fn flashvla_stream_equals_the_training_forward_on_the_cpu_twins() {
    let p = Policy::load_cpu(checkpoint("metaworld-flashvla")).unwrap();
    check_streaming(&p, &fixtures("metaworld-flashvla"), 1e-4);
}

#[test]
fn flashvla_stream_equals_the_training_forward_on_the_gpu() {
    let p = Policy::load_on(common::gpu(), checkpoint("metaworld-flashvla")).unwrap();
    check_streaming(&p, &fixtures("metaworld-flashvla"), 1e-4);
}

#[test]
fn nocausal_stream_equals_the_training_forward_on_the_cpu_twins() {
    let p = Policy::load_cpu(checkpoint("metaworld-nocausal")).unwrap();
    check_streaming(&p, &fixtures("metaworld-nocausal"), 1e-4);
}

#[test]
fn nocausal_stream_equals_the_training_forward_on_the_gpu() {
    let p = Policy::load_on(common::gpu(), checkpoint("metaworld-nocausal")).unwrap();
    check_streaming(&p, &fixtures("metaworld-nocausal"), 1e-4);
}
