//! The vision towers + connectors on the GPU against their CPU twin: SigLIP with both families'
//! connectors and Qwen2.5-VL's (LingBot-VLA), f32 and bf16 weights, awkward sizes (head_dim 12, an
//! odd patch grid), bad input, and both towers against Hugging Face transformers' own.

mod common;
use flashvla::model::config::PolicyConfig;
use flashvla::model::demo::{random_tensors, smolvla_flashvla_tiny, smolvla_vision_tiny};
use flashvla::model::reference::Oracle;
use flashvla::model::vision::{Connector, Tower, VisionConfig};
use flashvla::plan::vision::VisionEncoder;
use flashvla::plan::GpuModel;
use flashvla::weights::HostWeights;
use flashvla::{DType, Error};

fn with_vision(v: VisionConfig) -> PolicyConfig {
    let mut cfg = smolvla_flashvla_tiny();
    // The connector feeds the VLM: its width follows the tower's output.
    cfg.vlm.width = v.connector.out_dim();
    cfg.vision = Some(v);
    cfg.cameras = vec!["observation.images.top".into()];
    cfg.validate().unwrap();
    cfg
}

fn pi_tiny() -> VisionConfig {
    VisionConfig {
        hidden_size: 24,
        intermediate_size: 40,
        num_hidden_layers: 2,
        num_attention_heads: 2,
        patch_size: 3,
        image_size: 15,
        layer_norm_eps: 1e-6,
        tower: Tower::Siglip,
        connector: Connector::Linear { out_dim: 64 },
    }
}

/// Qwen2.5-VL's tower at a tiny size: 12 × 12 patches, 3 × 3 windows of 2 × 2 merge units, a
/// full-attention block between window blocks, head_dim 12.
fn qwen_tiny() -> VisionConfig {
    VisionConfig {
        hidden_size: 24,
        intermediate_size: 40,
        num_hidden_layers: 3,
        num_attention_heads: 2,
        patch_size: 2,
        image_size: 24,
        layer_norm_eps: 1e-6,
        tower: Tower::Qwen2_5 {
            temporal_patch_size: 2,
            spatial_merge_size: 2,
            window_size: 8,
            fullatt_block_indexes: vec![1],
        },
        connector: Connector::PatchMerger { out_dim: 64 },
    }
}

fn image(v: &VisionConfig, seed: u32) -> Vec<f32> {
    let n = 3 * v.image_size * v.image_size;
    (0..n)
        .map(|i| (((i as u32).wrapping_mul(2654435761) ^ seed) % 2001) as f32 / 1000.0 - 1.0)
        .collect()
}

#[test]
fn gpu_tower_matches_its_cpu_twin() {
    let gpu = common::gpu();
    for (name, v) in [
        ("smolvla", smolvla_vision_tiny()),
        ("pi05", pi_tiny()),
        ("qwen", qwen_tiny()),
    ] {
        for dtype in [DType::F32, DType::Bf16] {
            let cfg = with_vision(v.clone());
            let hw = HostWeights::from_tensors(&cfg, random_tensors(&cfg, 3), dtype).unwrap();
            let gw = GpuModel::upload(gpu, &cfg, &hw).unwrap();
            let enc = VisionEncoder::new(gpu, &v, gw.weights.vision.as_ref().unwrap()).unwrap();
            let oracle = Oracle::new(&cfg, &hw).unwrap();
            for seed in [1, 2] {
                let img = image(&v, seed);
                let want = oracle.encode_image(&img).unwrap();
                let got = enc.encode(gpu, &img).unwrap();
                assert_eq!(got.len(), v.tokens() * 64, "{name}");
                assert_eq!(want.len(), got.len());
                let scale = want.iter().fold(1f32, |m, x| m.max(x.abs()));
                let err = want
                    .iter()
                    .zip(&got)
                    .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
                assert!(
                    err <= common::F32_TOL * scale,
                    "{name} {dtype:?} image {seed}: max abs err {err} (scale {scale})"
                );
                assert!(
                    want.iter().any(|x| x.abs() > 1e-3),
                    "{name}: trivial output"
                );
            }
        }
    }
}

#[test]
fn bad_configs_and_images_are_errors() {
    let gpu = common::gpu();
    let mut v = smolvla_vision_tiny();
    v.num_attention_heads = 3;
    assert!(matches!(v.validate(), Err(Error::Config(_))));
    let mut v = smolvla_vision_tiny();
    v.patch_size = 5;
    assert!(v.validate().unwrap_err().to_string().contains("image_size"));
    let mut v = smolvla_vision_tiny();
    v.connector = Connector::PixelShuffle {
        scale: 3,
        out_dim: 64,
    };
    assert!(v.validate().unwrap_err().to_string().contains("grid"));
    let mut cfg = smolvla_flashvla_tiny();
    let mut v = pi_tiny();
    v.connector = Connector::Linear { out_dim: 65 };
    cfg.vision = Some(v);
    cfg.cameras = vec!["top".into()];
    assert!(cfg
        .validate()
        .unwrap_err()
        .to_string()
        .contains("VLM width"));

    // Qwen2.5-VL: windows must be equal, the merger and the tower go together, full-attention
    // blocks must exist.
    let qwen = |f: &dyn Fn(&mut VisionConfig)| {
        let mut v = qwen_tiny();
        f(&mut v);
        v.validate().unwrap_err().to_string()
    };
    assert!(qwen(&|v| v.image_size = 20).contains("equal windows"));
    assert!(qwen(&|v| v.connector = Connector::Linear { out_dim: 64 }).contains("patch_merger"));
    assert!(qwen(&|v| if let Tower::Qwen2_5 {
        fullatt_block_indexes,
        ..
    } = &mut v.tower
    {
        fullatt_block_indexes.push(3);
    })
    .contains("fullatt_block_indexes"));
    assert!(qwen(
        &|v| if let Tower::Qwen2_5 { window_size, .. } = &mut v.tower {
            *window_size = 6;
        }
    )
    .contains("window_size"));
    let mut v = pi_tiny();
    v.connector = Connector::PatchMerger { out_dim: 64 };
    assert!(v.validate().unwrap_err().to_string().contains("qwen2_5"));

    let v = smolvla_vision_tiny();
    let cfg = with_vision(v.clone());
    let hw = HostWeights::from_tensors(&cfg, random_tensors(&cfg, 3), DType::F32).unwrap();
    let gw = GpuModel::upload(gpu, &cfg, &hw).unwrap();
    let enc = VisionEncoder::new(gpu, &v, gw.weights.vision.as_ref().unwrap()).unwrap();
    let oracle = Oracle::new(&cfg, &hw).unwrap();
    let short = vec![0.0; 10];
    assert!(matches!(enc.encode(gpu, &short), Err(Error::Input(_))));
    let mut nan = image(&v, 1);
    nan[7] = f32::NAN;
    assert!(matches!(oracle.encode_image(&nan), Err(Error::Input(_))));
    assert!(matches!(enc.encode(gpu, &nan), Err(Error::Input(_))));
    // Still usable afterwards.
    assert!(enc.encode(gpu, &image(&v, 1)).is_ok());
}

/// Against Hugging Face transformers' own `SiglipVisionModel` + `Idefics3Connector` (SmolVLA) and
/// + PaliGemma's linear projector (π0.5): fixtures made by `tools/make_vision_fixtures.py`.
#[test]
fn tower_matches_hugging_face_transformers() {
    let gpu = common::gpu();
    for kind in [
        "smolvla",
        "pi05",
        "lingbot/qwen_tower_16",
        "lingbot/qwen_tower_24",
    ] {
        let file = match kind.split_once('/') {
            Some(_) => format!("{kind}.safetensors"),
            None => format!("vision_{kind}.safetensors"),
        };
        let path = format!("{}/tests/fixtures/{file}", env!("CARGO_MANIFEST_DIR"));
        let bytes = std::fs::read(&path).unwrap();
        let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
        let meta = meta.metadata().as_ref().expect("fixture metadata");
        let v: VisionConfig = serde_json::from_str(&meta["vision_config"]).unwrap();
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let f32s = |name: &str| -> (Vec<usize>, Vec<f32>) {
            let t = st.tensor(name).unwrap();
            let data = t
                .data()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect();
            (t.shape().to_vec(), data)
        };
        let cfg = with_vision(v.clone());
        let mut tensors = random_tensors(&cfg, 0);
        for (name, _) in v.schema() {
            let (shape, data) = f32s(&name);
            assert_eq!(shape, tensors[&name].0, "{kind}: {name}");
            tensors.insert(name, (shape, data));
        }
        let schema: Vec<String> = v.schema().into_iter().map(|(n, _)| n).collect();
        for name in st.names() {
            let extra = ["input.", "expected.", "debug."]
                .iter()
                .any(|p| name.starts_with(p));
            assert!(
                extra || schema.iter().any(|s| s == name),
                "{kind}: fixture tensor {name} is not in the schema"
            );
        }
        let hw = HostWeights::from_tensors(&cfg, tensors, DType::F32).unwrap();
        let gw = GpuModel::upload(gpu, &cfg, &hw).unwrap();
        let (_, img) = f32s("input.image");
        let (shape, want) = f32s("expected.tokens");
        assert_eq!(shape, vec![v.tokens(), v.connector.out_dim()]);
        let cpu = Oracle::new(&cfg, &hw).unwrap().encode_image(&img).unwrap();
        let got = VisionEncoder::new(gpu, &v, gw.weights.vision.as_ref().unwrap())
            .unwrap()
            .encode(gpu, &img)
            .unwrap();
        let scale = want.iter().fold(1f32, |m, x| m.max(x.abs()));
        assert!(
            want.iter().any(|x| x.abs() > 0.05),
            "{kind}: trivial reference"
        );
        for (what, out) in [("cpu twin", &cpu), ("gpu", &got)] {
            let err = want
                .iter()
                .zip(out.iter())
                .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
            // Tighter than F32_TOL: tanh-GELU in Qwen's merger would be off by ~1e-4.
            assert!(
                err <= 2e-5 * scale,
                "{kind} {what}: max abs err {err} against transformers (scale {scale})"
            );
        }
    }
}
