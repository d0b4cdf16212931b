//! Parity helpers shared by the tests that hold flashvla to PyTorch fixtures (`lerobot.rs`, the
//! tiny random LeRobot policies; `metaworld.rs`, the trained Meta-World policies): reading a
//! fixture's safetensors, turning its inputs into an [`Observation`], and the isolated-chunk and
//! streaming-tick comparisons.

use flashvla::model::config::PolicyConfig;
use flashvla::model::{select_cameras, Observation};
use flashvla::preprocess::image::{prepare, Frame};
use flashvla::Policy;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

pub struct Tensors(pub HashMap<String, (Vec<usize>, Vec<f32>)>);

pub fn load(path: PathBuf) -> Tensors {
    let bytes = std::fs::read(path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut m = HashMap::new();
    for (name, t) in st.tensors() {
        let d = t.data();
        let v: Vec<f32> = match t.dtype() {
            safetensors::Dtype::I64 => d
                .chunks_exact(8)
                .map(|b| i64::from_le_bytes(b.try_into().unwrap()) as f32)
                .collect(),
            _ => d
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect(),
        };
        m.insert(name, (t.shape().to_vec(), v));
    }
    Tensors(m)
}

impl Tensors {
    pub fn get(&self, n: &str) -> &(Vec<usize>, Vec<f32>) {
        self.0.get(n).unwrap_or_else(|| panic!("fixture lacks {n}"))
    }
}

pub fn max_err(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs()))
}

/// The fixture's inputs as flashvla's model-ready observation (images prepared as the family
/// does it, the preprocessor's padding dropped from the prompt) and the noise.
pub fn observation(cfg: &PolicyConfig, inp: &Tensors) -> (Observation, Vec<f32>) {
    let size = cfg.vision.as_ref().unwrap().image_size;
    let family = flashvla::families::of(cfg.family);
    let (padding, norm) = (family.padding(), family.pixel_norm());
    let images = select_cameras(&cfg.cameras, cfg.empty_cameras, |cam| {
        Ok(inp.0.get(cam).map(|(shape, img)| {
            let frame = Frame::F32Chw {
                height: shape[1],
                width: shape[2],
                data: img,
            };
            prepare(&frame, size, padding, norm).unwrap()
        }))
    })
    .unwrap();
    let (_, ids) = inp.get("observation.language.tokens");
    let (_, mask) = inp.get("observation.language.attention_mask");
    let tokens = ids
        .iter()
        .zip(mask)
        .filter(|(_, &m)| m != 0.0)
        .map(|(&t, _)| t as u32)
        .collect();
    let obs = Observation {
        images,
        tokens,
        state: inp.get("observation.state").1.clone(),
    };
    (obs, inp.get("noise").1.clone())
}

/// The checkpoint in `d` on the GPU: its isolated chunk against the fixture's, to 1e-4.
pub fn check_gpu_actions(d: &Path) {
    check_isolated(&Policy::load_on(super::gpu(), d).unwrap(), d, 1e-4);
}

/// `policy`'s isolated chunk from the fixture's inputs and noise (in `fixtures`) against the
/// `action` LeRobot's `predict_action_chunk` gave, to `tol`.
pub fn check_isolated(policy: &Policy, fixtures: &Path, tol: f32) {
    let inp = load(fixtures.join("inputs.safetensors"));
    let out = load(fixtures.join("outputs.safetensors"));
    let (obs, noise) = observation(policy.config(), &inp);
    let chunk = policy.decode_isolated(&obs, Some(&noise), 0).unwrap();
    let e = max_err(&chunk.concat(), &out.get("action").1);
    assert!(e <= tol, "actions: max abs err {e} against LeRobot");
}

/// FlashVLA's streaming fine-tunes against the PyTorch reference tick built from LeRobot's
/// modules (`tools/make_lerobot_fixtures.py pi05_flashvla smolvla_flashvla`): from a reset with
/// the fixture's slot-0 noise and its fresh noise each tick, every tick's velocity over the real
/// slots (recovered from the buffer before and after the Euler step) and every popped chunk match
/// to `tol`.
pub fn check_streaming(policy: &Policy, d: &Path, tol: f32) {
    let inp = load(d.join("inputs.safetensors"));
    let (obs, noise0) = observation(policy.config(), &inp);
    check_stream_of(policy, d, &obs, &noise0, tol);
}

/// [`check_streaming`] from an observation and slot-0 noise already read.
pub fn check_stream_of(policy: &Policy, d: &Path, obs: &Observation, noise0: &[f32], tol: f32) {
    let out = load(d.join("outputs.safetensors"));
    let cfg = policy.config().clone();
    assert!(cfg.streaming);
    let (n, c, a) = (
        cfg.stream.num_slots,
        cfg.stream.chunk_size,
        cfg.max_action_dim,
    );
    let (fshape, fresh) = out.get("noise.fresh");
    let ticks = fshape[0];
    let sl = c * a;
    let mut s = policy
        .streamer(flashvla::StreamOptions { seed: 0 })
        .unwrap();
    s.reset_with_noise(Some(noise0)).unwrap();
    s.observe(obs).unwrap();
    for k in 0..ticks {
        s.set_next_noise(&fresh[k * sl..(k + 1) * sl]).unwrap();
        let before = s.buffer().unwrap();
        let step = s.step().unwrap();
        let after = s.buffer().unwrap();
        let (_, v) = out.get(&format!("tick.{k}.v"));
        let real = (k + 1).min(n);
        // v = (x − x′)·N, where x′ is the same slot after the step (cold) or one slot to the left
        // (steady, after the shift). The popped slot 0 is checked through the chunk below.
        let first = if real < n { 0 } else { 1 };
        for slot in first..real {
            let to = if real < n { slot } else { slot - 1 };
            let ours: Vec<f32> = (0..sl)
                .map(|j| (before[slot * sl + j] - after[to * sl + j]) * n as f32)
                .collect();
            let e = max_err(&ours, &v[slot * sl..(slot + 1) * sl]);
            assert!(e <= tol, "tick {k} slot {slot}: velocity max abs err {e}");
        }
        match out.0.get(&format!("tick.{k}.action")) {
            Some((_, want)) => {
                assert!(!step.is_hold(), "tick {k}: expected a chunk");
                let e = max_err(&step.actions().concat(), want);
                assert!(
                    e <= tol,
                    "tick {k}: actions max abs err {e} against the reference"
                );
            }
            None => assert!(step.is_hold(), "tick {k}: expected the cold-start hold"),
        }
    }
}
