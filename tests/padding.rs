//! During the cold start only the first k+1 slots are real: whatever the padded slots hold must not
//! reach a real slot, through the whole policy, on the GPU step plan and on the CPU twins.

mod common;
use flashvla::kernels::flow::FlowState;
use flashvla::model::demo::{pi05_flashvla_tiny, random_tensors, smolvla_flashvla_tiny};
use flashvla::model::reference::{Oracle, SuffixSpec};
use flashvla::model::{prepare_state, DecodeMode, Observation};
use flashvla::plan::{GpuDecoder, GpuModel};
use flashvla::util::SplitMix;
use flashvla::weights::HostWeights;
use flashvla::DType;
use std::sync::Arc;

#[test]
fn padded_slots_never_matter() {
    let g = common::gpu();
    for cfg in [smolvla_flashvla_tiny(), pi05_flashvla_tiny()] {
        let host = HostWeights::from_tensors(&cfg, random_tensors(&cfg, 3), DType::F32).unwrap();
        let model = Arc::new(GpuModel::upload(g, &cfg, &host).unwrap());
        let oracle = Oracle::new(&cfg, &host).unwrap();
        let (n, c, a) = (
            cfg.stream.num_slots,
            cfg.stream.chunk_size,
            cfg.max_action_dim,
        );
        let sl = c * a;
        let obs = Observation {
            images: Vec::new(),
            tokens: vec![4, 8, 15, 16, 23],
            state: vec![0.2; cfg.state_dim],
        };
        let state = prepare_state(&cfg, &obs).unwrap();
        let t: Vec<f32> = (0..n).map(|l| (l + 1) as f32 / n as f32).collect();
        let tables = oracle.time_tables(&t);
        let prefix = oracle.prefill(&obs.images, &obs.tokens, &state).unwrap();
        let mut rng = SplitMix::new(8);
        for real in 1..n {
            let levels: Vec<u32> = (0..n * c)
                .map(|tok| {
                    (if tok / c < real {
                        n - real + tok / c
                    } else {
                        n - 1
                    }) as u32
                })
                .collect();
            let mut clean = rng.vec(n * sl, 1.0);
            clean[real * sl..].iter_mut().for_each(|v| *v = 0.0);
            let mut dirty = clean.clone();
            dirty[real * sl..]
                .iter_mut()
                .for_each(|v| *v = rng.uniform(-50.0, 50.0));
            // CPU twins: the velocity of every real token is bit-identical.
            let spec = SuffixSpec {
                levels: levels.clone(),
                block_len: c,
                suffix_keys: cfg.stream.suffix_keys(),
            };
            let v0 = oracle.expert(&tables, &prefix, &clean, &spec).unwrap();
            let v1 = oracle.expert(&tables, &prefix, &dirty, &spec).unwrap();
            assert_eq!(
                v0[..real * sl],
                v1[..real * sl],
                "{:?} cpu, {real} real slots",
                cfg.family
            );
            // GPU plan: a cold tick leaves the same real slots (and zeroes the padding either way).
            let run = |buf: &[f32]| {
                let mut dec = GpuDecoder::new(g, &model, DecodeMode::Streaming).unwrap();
                dec.observe(&obs.images, &obs.tokens, &state).unwrap();
                dec.set_buffer(buf).unwrap();
                dec.tick(&levels, &FlowState::cold(1, 5, real as u32), None, None)
                    .unwrap();
                dec.read_buffer().unwrap()
            };
            let (b0, b1) = (run(&clean), run(&dirty));
            assert_eq!(b0, b1, "{:?} gpu, {real} real slots", cfg.family);
            assert!(
                b0[(real + 1) * sl..].iter().all(|&v| v == 0.0),
                "slots after the fresh one are zero"
            );
        }
    }
}
