//! The one observation decoder (`preprocess::lerobot` over `preprocess::raw` arrays): every
//! layout and dtype it takes, every refusal naming its key, and the three surfaces — the
//! wheel's path (named raw arrays), `predict` (a safetensors file) and `serve` (msgpack-numpy
//! through a key map) — decoding one observation to the same model inputs, bit for bit.

use flashvla::control::worker::{PolicySource, PolicyWorker, WorkerOptions};
use flashvla::preprocess::lerobot::{Expect, Image, Prompt, RawObservation};
use flashvla::preprocess::raw::{Dtype, RawArray};
use flashvla::serve::keys::{parse_request, ImageKey, KeyChoice, KeyMap};
use flashvla::serve::msgpack;
use flashvla::{Device, Policy, Preprocessor};
use rmpv::Value;
use std::borrow::Cow;
use std::path::PathBuf;
use std::sync::OnceLock;

fn dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/lerobot/pi05_tiny")
}

/// π0.5's tiny LeRobot checkpoint on the CPU twins: two cameras, the state in the prompt.
fn policy() -> &'static (Policy, Preprocessor) {
    static P: OnceLock<(Policy, Preprocessor)> = OnceLock::new();
    P.get_or_init(|| {
        let p = Policy::builder(dir())
            .device(Device::CpuTwins)
            .load()
            .unwrap();
        let pre = p.preprocessor(None).unwrap();
        (p, pre)
    })
}

fn expect() -> Expect {
    Expect {
        state_dim: policy().0.config().state_dim,
        noise_shape: None,
    }
}

fn raw<'a>(dtype: Dtype, shape: &[usize], bytes: Vec<u8>) -> RawArray<'a> {
    RawArray::new("x", dtype, shape.to_vec(), bytes).unwrap()
}

fn le<T: Copy, const N: usize>(v: &[T], f: impl Fn(T) -> [u8; N]) -> Vec<u8> {
    v.iter().flat_map(|&x| f(x)).collect()
}

/// `[3, H, W]` → `[H, W, 3]`.
fn hwc<T: Copy>(chw: &[T], h: usize, w: usize) -> Vec<T> {
    (0..h * w)
        .flat_map(|p| (0..3).map(move |c| chw[c * h * w + p]))
        .collect()
}

/// A deterministic `[3, H, W]` u8 image.
fn pixels(h: usize, w: usize, seed: usize) -> Vec<u8> {
    (0..3 * h * w)
        .map(|i| ((i * 37 + seed * 11) % 256) as u8)
        .collect()
}

fn chw_of(img: &Image<'_>) -> Vec<f32> {
    img.frame().to_chw().unwrap().2
}

#[test]
fn every_image_layout_and_dtype_reads_as_the_same_frame() {
    let (h, w) = (4, 5);
    let px = pixels(h, w, 1);
    let want_u8 = chw_of(&Image::decode("k", raw(Dtype::U8, &[h, w, 3], hwc(&px, h, w))).unwrap());
    let bytes = [
        ("u8 CHW", raw(Dtype::U8, &[3, h, w], px.clone())),
        (
            "u8 HWC, batch of 1",
            raw(Dtype::U8, &[1, h, w, 3], hwc(&px, h, w)),
        ),
        (
            "int64 HWC",
            raw(
                Dtype::I64,
                &[h, w, 3],
                le(&hwc(&px, h, w), |x| i64::from(x).to_le_bytes()),
            ),
        ),
        (
            "uint16 CHW",
            raw(
                Dtype::U16,
                &[3, h, w],
                le(&px, |x| u16::from(x).to_le_bytes()),
            ),
        ),
    ];
    for (what, a) in bytes {
        let img = Image::decode("k", a).unwrap();
        assert_eq!((img.height(), img.width()), (h, w), "{what}");
        assert_eq!(chw_of(&img), want_u8, "{what}");
    }
    let f: Vec<f32> = px.iter().map(|&x| x as f32 / 255.0).collect();
    let want_f =
        chw_of(&Image::decode("k", raw(Dtype::F32, &[3, h, w], le(&f, f32::to_le_bytes))).unwrap());
    let floats = [
        (
            "f32 HWC",
            raw(Dtype::F32, &[h, w, 3], le(&hwc(&f, h, w), f32::to_le_bytes)),
        ),
        (
            "f64 CHW, batch of 1",
            raw(
                Dtype::F64,
                &[1, 3, h, w],
                le(&f, |x| f64::from(x).to_le_bytes()),
            ),
        ),
    ];
    for (what, a) in floats {
        assert_eq!(chw_of(&Image::decode("k", a).unwrap()), want_f, "{what}");
    }
    // Both layouts fit [3, H, 3]: bytes are read HWC, floats CHW (LeRobot's own layouts).
    let b = Image::decode("k", raw(Dtype::U8, &[3, 7, 3], vec![0; 63])).unwrap();
    assert_eq!((b.height(), b.width()), (3, 7));
    let f = Image::decode("k", raw(Dtype::F32, &[3, 7, 3], vec![0; 252])).unwrap();
    assert_eq!((f.height(), f.width()), (7, 3));
    // Aligned f32 CHW is read in place.
    let v = vec![0.5f32; 3 * h * w];
    let a = RawArray::new("k", Dtype::F32, vec![3, h, w], bytemuck::cast_slice(&v)).unwrap();
    let img = Image::decode("k", a).unwrap();
    match img.frame() {
        flashvla::Frame::F32Chw { data, .. } => assert_eq!(data.as_ptr(), v.as_ptr()),
        other => panic!("{other:?}"),
    }
}

#[test]
fn each_refusal_names_its_key_and_value() {
    let (_, pre) = policy();
    let img = "observation.images.top";
    let image_cases: Vec<(RawArray, &str)> = vec![
        (raw(Dtype::Bool, &[2, 2, 3], vec![0; 12]), "camera `observation.images.top` is bool [2, 2, 3]; expected floats in [0, 1] or uint8, as [H, W, 3] or [3, H, W]"),
        (raw(Dtype::U8, &[4, 4], vec![0; 16]), "is uint8 [4, 4]; expected floats"),
        (raw(Dtype::F32, &[4, 20, 12], vec![0; 3840]), "expected floats in [0, 1]"),
        (raw(Dtype::U8, &[2, 4, 4, 3], vec![0; 96]), "`observation.images.top` has a batch of 2"),
        (raw(Dtype::U8, &[0, 4, 3], vec![]), "camera `observation.images.top` is empty"),
        (
            raw(Dtype::F32, &[3, 1, 1], le(&[0.0, f32::NAN, 0.0], f32::to_le_bytes)),
            "`observation.images.top` element 1 is NaN",
        ),
        (
            raw(Dtype::F64, &[3, 1, 1], le(&[0.0, 0.0, 1e300], f64::to_le_bytes)),
            "`observation.images.top` element 2 is 1e300, beyond f32's range",
        ),
        (
            raw(Dtype::I32, &[1, 1, 3], le(&[0, -1, 0], i32::to_le_bytes)),
            "camera `observation.images.top` element 1 is -1; an integer image holds pixel values 0..=255",
        ),
        (
            raw(Dtype::U64, &[1, 1, 3], le(&[u64::MAX, 0, 0], u64::to_le_bytes)),
            "element 0 is 18446744073709551615; an integer image",
        ),
    ];
    for (a, needle) in image_cases {
        let e = Image::decode(img, a).unwrap_err().to_string();
        assert!(e.contains(needle), "{needle}: {e}");
    }

    let top = Image::decode("top", raw(Dtype::U8, &[20, 12, 3], vec![7; 720])).unwrap();
    let state = |a: RawArray<'static>| RawObservation {
        cameras: vec![("top".into(), top.clone())],
        state: vec![(Cow::Borrowed("observation.state"), a)],
        prompt: Some(Prompt::Task {
            key: "task".into(),
            text: "x".into(),
        }),
        ..Default::default()
    };
    let five = |d: Dtype, v: Vec<u8>| raw(d, &[5], v);
    let tokens = |ids: RawArray<'static>, mask: Option<RawArray<'static>>| RawObservation {
        prompt: Some(Prompt::Tokens { ids, mask }),
        ..state(five(Dtype::F32, vec![0; 20]))
    };
    let ex = expect();
    let cases: Vec<(RawObservation, Expect, &str)> = vec![
        (RawObservation::default(), ex, "the observation has no `observation.state`"),
        (
            state(five(Dtype::U64, le(&[0, 0, u64::MAX, 0, 0], u64::to_le_bytes))),
            ex,
            "`observation.state` element 2 is 18446744073709551615, an integer f32 cannot hold exactly",
        ),
        (
            state(five(Dtype::I32, le(&[16_777_217, 0, 0, 0, 0], i32::to_le_bytes))),
            ex,
            "`observation.state` element 0 is 16777217",
        ),
        (
            state(five(Dtype::F64, le(&[0.0, 1e300, 0.0, 0.0, 0.0], f64::to_le_bytes))),
            ex,
            "`observation.state` element 1 is 1e300, beyond f32's range",
        ),
        (
            state(five(Dtype::F64, le(&[0.0, 0.0, f64::INFINITY, 0.0, 0.0], f64::to_le_bytes))),
            ex,
            "`observation.state` element 2 is inf",
        ),
        (
            state(raw(Dtype::F32, &[4], vec![0; 16])),
            ex,
            "the state (`observation.state`) has 4 values, the policy expects 5",
        ),
        (
            state(raw(Dtype::F32, &[2, 5], vec![0; 40])),
            ex,
            "`observation.state` has a batch of 2",
        ),
        (
            RawObservation {
                prompt: None,
                ..state(five(Dtype::F32, vec![0; 20]))
            },
            ex,
            "the observation has neither `task` nor `observation.language.tokens`",
        ),
        (
            RawObservation {
                prompt: Some(Prompt::Task {
                    key: "task".into(),
                    text: "a".repeat(16385).into(),
                }),
                ..state(five(Dtype::F32, vec![0; 20]))
            },
            ex,
            "`task` is 16385 bytes; at most 16384",
        ),
        (
            tokens(raw(Dtype::F32, &[2], le(&[1.0f32, 1.5], f32::to_le_bytes)), None),
            ex,
            "`observation.language.tokens` element 1 is 1.5; expected integers",
        ),
        (
            tokens(raw(Dtype::I64, &[2], le(&[1i64, -1], i64::to_le_bytes)), None),
            ex,
            "token id -1 is negative",
        ),
        (
            tokens(raw(Dtype::U64, &[1], le(&[1u64 << 32], u64::to_le_bytes)), None),
            ex,
            "token id 4294967296 does not fit in 32 bits",
        ),
        (
            tokens(
                raw(Dtype::I64, &[2], vec![0; 16]),
                Some(raw(Dtype::Bool, &[3], vec![1; 3])),
            ),
            ex,
            "observation.language.tokens (2) and attention_mask (3) differ in length",
        ),
        (
            RawObservation {
                noise: Some(("noise".into(), raw(Dtype::F64, &[1], 1e300f64.to_le_bytes().to_vec()))),
                ..state(five(Dtype::F32, vec![0; 20]))
            },
            ex,
            "`noise` element 0 is 1e300, beyond f32's range",
        ),
        (
            RawObservation {
                noise: Some(("noise".into(), raw(Dtype::F32, &[2, 2], vec![0; 16]))),
                ..state(five(Dtype::F32, vec![0; 20]))
            },
            Expect {
                noise_shape: Some([6, 8]),
                ..ex
            },
            "`noise` is float32 [2, 2]; expected float [6, 8]",
        ),
    ];
    for (o, ex, needle) in cases {
        let e = o
            .decode(pre, &ex)
            .err()
            .unwrap_or_else(|| panic!("{needle}: accepted"));
        assert!(e.to_string().contains(needle), "{needle}: {e}");
    }
    let e = RawArray::new("observation.state", Dtype::F32, vec![5], vec![0u8; 19])
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("`observation.state` is float32 [5] in 19 bytes; that shape needs 20"),
        "{e}"
    );
}

#[test]
fn integer_states_and_token_ids_of_any_width_are_taken_exactly() {
    let (_, pre) = policy();
    let mut o = RawObservation {
        state: vec![(
            "observation.state".into(),
            raw(
                Dtype::U64,
                &[1, 5],
                le(&[1u64 << 40, 16_777_216, 0, 3, 1], u64::to_le_bytes),
            ),
        )],
        prompt: Some(Prompt::Tokens {
            ids: raw(
                Dtype::F64,
                &[1, 3],
                le(&[5.0f64, 6.0, 0.0], f64::to_le_bytes),
            ),
            mask: Some(raw(Dtype::Bool, &[3], vec![1, 1, 0])),
        }),
        ..Default::default()
    };
    let top = raw(Dtype::U8, &[20, 12, 3], vec![7; 720]);
    o.cameras
        .push(("top".into(), Image::decode("top", top).unwrap()));
    let d = o.decode(pre, &expect()).unwrap();
    assert_eq!(
        d.obs.state,
        vec![2f32.powi(40), 16_777_216.0, 0.0, 3.0, 1.0]
    );
    assert_eq!(d.obs.tokens, vec![5, 6]);
    assert_eq!(d.obs.images.len(), 1, "side may be absent (empty_cameras)");
}

/// One observation through each surface's adapter: the same model inputs, bit for bit, and
/// the same refusal of a uint64 state f32 cannot hold.
#[test]
fn the_wheel_predict_and_serve_decode_one_observation_alike() {
    let (policy, pre) = policy();
    let cfg = policy.config();
    let (th, tw, sh, sw) = (20, 12, 10, 18);
    let top: Vec<f32> = pixels(th, tw, 2)
        .iter()
        .map(|&x| x as f32 / 255.0)
        .collect();
    let side = pixels(sh, sw, 3); // CHW bytes
    let state = [0.25f32, -1.5, 3.0, 0.125, 2.0];
    let noise: Vec<f32> = (0..6 * 8).map(|i| (i as f32 - 24.0) / 16.0).collect();
    let task = "put the cream cheese in the bowl";

    // predict: a safetensors file — top f32 CHW, side u8 HWC, state f32, the task as metadata.
    let side_hwc = hwc(&side, sh, sw);
    let views = vec![
        (
            "observation.images.top",
            safetensors::Dtype::F32,
            vec![3, th, tw],
            le(&top, f32::to_le_bytes),
        ),
        (
            "observation.images.side",
            safetensors::Dtype::U8,
            vec![sh, sw, 3],
            side_hwc.clone(),
        ),
        (
            "observation.state",
            safetensors::Dtype::F32,
            vec![5],
            le(&state, f32::to_le_bytes),
        ),
        (
            "noise",
            safetensors::Dtype::F32,
            vec![6, 8],
            le(&noise, f32::to_le_bytes),
        ),
    ];
    let st = |views: &[(&str, safetensors::Dtype, Vec<usize>, Vec<u8>)]| {
        let tv: Vec<(String, safetensors::tensor::TensorView)> = views
            .iter()
            .map(|(n, d, s, b)| {
                (
                    n.to_string(),
                    safetensors::tensor::TensorView::new(*d, s.clone(), b).unwrap(),
                )
            })
            .collect();
        let meta = [("task".to_string(), task.to_string())]
            .into_iter()
            .collect();
        safetensors::serialize(tv, Some(meta)).unwrap()
    };
    let bytes = st(&views);
    let label = std::path::Path::new("inputs.safetensors");
    let from_predict =
        flashvla::predict::read_observation(&bytes, label, policy, &dir(), None).unwrap();

    // The wheel's path: named raw arrays — top f32 HWC with a batch of 1, side int64 CHW,
    // state f64 [1, 5].
    let named = vec![
        (
            "observation.images.top",
            raw(
                Dtype::F32,
                &[1, th, tw, 3],
                le(&hwc(&top, th, tw), f32::to_le_bytes),
            ),
        ),
        (
            "observation.images.side",
            raw(
                Dtype::I64,
                &[3, sh, sw],
                le(&side, |x| i64::from(x).to_le_bytes()),
            ),
        ),
        (
            "observation.state",
            raw(
                Dtype::F64,
                &[1, 5],
                le(&state, |x| f64::from(x).to_le_bytes()),
            ),
        ),
        (
            "noise",
            raw(Dtype::F32, &[6, 8], le(&noise, f32::to_le_bytes)),
        ),
        ("observation.other", raw(Dtype::Bool, &[1], vec![1])),
    ];
    let from_wheel = RawObservation::from_lerobot(named, Some(task.into()))
        .unwrap()
        .decode(pre, &expect())
        .unwrap();

    // serve: msgpack-numpy through a key map — top f32 CHW, side u8 CHW, state a list of
    // numpy float32 scalars.
    let worker = PolicyWorker::spawn(WorkerOptions::new(
        PolicySource::Dir(dir()),
        Device::CpuTwins,
    ))
    .unwrap();
    let info = worker.info();
    let keys = KeyMap {
        name: "lerobot".into(),
        state: vec!["observation.state".into()],
        images: ["top", "side"]
            .iter()
            .map(|c| ImageKey {
                key: format!("observation.images.{c}"),
                camera: c.to_string(),
            })
            .collect(),
        prompt: "task".into(),
        default_prompt: None,
        noise: "noise".into(),
    };
    let np_f32 = |x: f32| {
        Value::Map(vec![
            (
                Value::Binary(b"__npgeneric__".to_vec()),
                Value::Boolean(true),
            ),
            (Value::Binary(b"data".to_vec()), Value::F64(x.into())),
            (Value::Binary(b"dtype".to_vec()), Value::from("<f4")),
        ])
    };
    let request = |state: Value| {
        msgpack::map(vec![
            (
                "observation.images.top",
                msgpack::ndarray_f32(&[3, th, tw], &top),
            ),
            (
                "observation.images.side",
                msgpack::ndarray_u8(&[3, sh, sw], &side),
            ),
            ("observation.state", state),
            ("task", Value::from(task)),
            (
                "noise",
                msgpack::ndarray_f32(&[info.chunk_rows, info.max_action_dim], &noise),
            ),
        ])
    };
    let choice = KeyChoice::Fixed(keys);
    let list = Value::Array(state.iter().map(|&x| np_f32(x)).collect());
    let from_serve = parse_request(&request(list), &choice, info)
        .unwrap()
        .request;

    for (what, obs, n) in [
        ("wheel", &from_wheel.obs, &from_wheel.noise),
        ("serve", &from_serve.obs, &from_serve.noise),
    ] {
        assert_eq!(obs.state, from_predict.obs.state, "{what}: state");
        assert_eq!(obs.tokens, from_predict.obs.tokens, "{what}: tokens");
        assert_eq!(obs.images, from_predict.obs.images, "{what}: images");
        assert_eq!(n, &from_predict.noise, "{what}: noise");
    }
    assert_eq!(from_predict.obs.images.len(), cfg.cameras.len());
    assert_eq!(from_predict.obs.state, state);

    // A uint64 state past f32's exact integers: refused alike, by key and value.
    let big = le(&[0, 0, 0, u64::MAX, 0], u64::to_le_bytes);
    let mut bad_views = views.clone();
    bad_views[2] = (
        "observation.state",
        safetensors::Dtype::U64,
        vec![5],
        big.clone(),
    );
    let e_predict =
        flashvla::predict::read_observation(&st(&bad_views), label, policy, &dir(), None)
            .err()
            .unwrap()
            .to_string();
    let nd = Value::Map(vec![
        (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
        (Value::Binary(b"data".to_vec()), Value::Binary(big.clone())),
        (Value::Binary(b"dtype".to_vec()), Value::from("<u8")),
        (
            Value::Binary(b"shape".to_vec()),
            Value::Array(vec![Value::from(5u64)]),
        ),
    ]);
    let e_serve = parse_request(&request(nd), &choice, info)
        .err()
        .unwrap()
        .to_string();
    let e_wheel = RawObservation {
        state: vec![("observation.state".into(), raw(Dtype::U64, &[5], big))],
        ..Default::default()
    }
    .decode(pre, &expect())
    .err()
    .unwrap()
    .to_string();
    let needle =
        "`observation.state` element 3 is 18446744073709551615, an integer f32 cannot hold exactly";
    for (what, e) in [
        ("predict", e_predict),
        ("serve", e_serve),
        ("wheel", e_wheel),
    ] {
        assert!(e.contains(needle), "{what}: {e}");
    }
}
