//! Image preparation against LeRobot's own functions (SmolVLA's `resize_with_pad`, π0.5's
//! `resize_with_pad_torch`): fixtures from `tools/make_vision_fixtures.py preprocessing`.

use flashvla::preprocess::image::{empty, prepare, Frame, Padding, PixelNorm};
use flashvla::Error;

fn fixture() -> Vec<u8> {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/image_prep.safetensors"
    );
    std::fs::read(path).unwrap()
}

fn f32s(st: &safetensors::SafeTensors, name: &str) -> (Vec<usize>, Vec<f32>) {
    let t = st.tensor(name).unwrap();
    let d = t
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    (t.shape().to_vec(), d)
}

#[test]
fn matches_lerobot_resize_with_pad_for_both_families() {
    let bytes = fixture();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let u8t = st.tensor("in.u8").unwrap();
    let (uh, uw) = (u8t.shape()[0], u8t.shape()[1]);
    let inputs: Vec<(&str, Vec<usize>, Vec<f32>)> = ["f32", "small"]
        .iter()
        .map(|n| {
            let (s, d) = f32s(&st, &format!("in.{n}"));
            (*n, s, d)
        })
        .collect();
    let mut frames: Vec<(&str, Frame)> = inputs
        .iter()
        .map(|(n, s, d)| {
            (
                *n,
                Frame::F32Chw {
                    height: s[1],
                    width: s[2],
                    data: d,
                },
            )
        })
        .collect();
    frames.push((
        "u8",
        Frame::U8Hwc {
            height: uh,
            width: uw,
            data: u8t.data(),
        },
    ));
    for (name, frame) in &frames {
        for (fam, size, pad) in [
            ("smolvla", 16, Padding::LeftTop),
            ("pi05", 15, Padding::Centered),
        ] {
            let (shape, want) = f32s(&st, &format!("{fam}.{name}"));
            assert_eq!(shape, vec![3, size, size]);
            let got = prepare(frame, size, pad, PixelNorm::SignedUnit).unwrap();
            let err = want
                .iter()
                .zip(&got)
                .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
            assert!(err <= 2e-6, "{fam} {name}: max abs err {err}");
            assert!(
                want.iter().any(|&v| v == -1.0),
                "{fam} {name}: no padding in the case"
            );
        }
        // LingBot-VLA: `resize_with_pad_item` is LeRobot SmolVLA's resize (left/top black
        // padding), then Qwen's processor maps [0, 1] with CLIP's mean and std.
        let (_, smol) = f32s(&st, &format!("smolvla.{name}"));
        let (mean, std) = (
            [0.481_454_66f32, 0.457_827_5, 0.408_210_73],
            [0.268_629_54f32, 0.261_302_6, 0.275_777_1],
        );
        let got = prepare(frame, 16, Padding::LeftTop, PixelNorm::ClipMeanStd).unwrap();
        let plane = 16 * 16;
        let err = smol
            .iter()
            .enumerate()
            .map(|(i, &v)| ((v + 1.0) / 2.0 - mean[i / plane]) / std[i / plane])
            .zip(&got)
            .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
        assert!(err <= 1e-5, "lingbot {name}: max abs err {err}");
    }
}

#[test]
fn bad_frames_are_errors_and_empty_cameras_are_minus_one() {
    let short = Frame::U8Hwc {
        height: 4,
        width: 4,
        data: &[0; 10],
    };
    assert!(matches!(
        prepare(&short, 8, Padding::LeftTop, PixelNorm::SignedUnit),
        Err(Error::Input(_))
    ));
    let mut v = vec![0.5; 3 * 4 * 4];
    v[5] = f32::INFINITY;
    let inf = Frame::F32Chw {
        height: 4,
        width: 4,
        data: &v,
    };
    let e = prepare(&inf, 8, Padding::Centered, PixelNorm::SignedUnit)
        .unwrap_err()
        .to_string();
    assert!(e.contains("inf"), "{e}");
    assert!(empty(4).iter().all(|&x| x == -1.0));
    // A frame at the model size passes through (×2 − 1 only).
    let same = vec![0.25; 3 * 8 * 8];
    let f = Frame::F32Chw {
        height: 8,
        width: 8,
        data: &same,
    };
    assert!(prepare(&f, 8, Padding::Centered, PixelNorm::SignedUnit)
        .unwrap()
        .iter()
        .all(|&x| x == -0.5));
}
