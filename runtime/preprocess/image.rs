//! Camera images → the vision tower's input, as each family's LeRobot code prepares them.
//!
//! Both families take RGB in [0, 1] (u8 frames are divided by 255), resize without distortion
//! (PyTorch's `F.interpolate(mode="bilinear", align_corners=False)`, no antialiasing) so the
//! image fits the model size, pad the rest with 0, and map [0, 1] → [−1, 1]:
//! - SmolVLA (`resize_with_pad`): padding on the **left and top**; no clamping.
//! - π0.5 (openpi's `resize_with_pad_torch`): **centred** padding; the resized image is clamped
//!   to [0, 1]. An image already at the model size is passed through untouched.
//!
//! The arithmetic follows PyTorch's kernel (source index `(dst + ½)·in/out − ½`, clamped at 0;
//! f32 weights), so outputs agree to float rounding.

use crate::error::{Error, Result};

pub use crate::families::{Padding, PixelNorm};

/// A camera frame as clients send it.
#[derive(Clone, Copy, Debug)]
pub enum Frame<'a> {
    /// `[H, W, 3]` bytes.
    U8Hwc {
        /// Rows.
        height: usize,
        /// Columns.
        width: usize,
        /// `height · width · 3` bytes.
        data: &'a [u8],
    },
    /// `[3, H, W]` floats in [0, 1].
    F32Chw {
        /// Rows.
        height: usize,
        /// Columns.
        width: usize,
        /// `3 · height · width` floats.
        data: &'a [f32],
    },
}

impl Frame<'_> {
    /// `[3, H, W]` f32 in [0, 1], checked.
    pub fn to_chw(&self) -> Result<(usize, usize, Vec<f32>)> {
        match *self {
            Frame::U8Hwc {
                height,
                width,
                data,
            } => {
                if height == 0 || width == 0 || data.len() != height * width * 3 {
                    return Err(Error::Input(format!(
                        "a u8 image [{height}, {width}, 3] needs {} bytes, got {}",
                        height * width * 3,
                        data.len()
                    )));
                }
                let mut out = vec![0.0; data.len()];
                for (p, px) in data.chunks_exact(3).enumerate() {
                    for c in 0..3 {
                        out[c * height * width + p] = px[c] as f32 / 255.0;
                    }
                }
                Ok((height, width, out))
            }
            Frame::F32Chw {
                height,
                width,
                data,
            } => {
                if height == 0 || width == 0 || data.len() != 3 * height * width {
                    return Err(Error::Input(format!(
                        "an f32 image [3, {height}, {width}] needs {} values, got {}",
                        3 * height * width,
                        data.len()
                    )));
                }
                if let Some(i) = data.iter().position(|v| !v.is_finite()) {
                    return Err(Error::Input(format!("image value {i} is {}", data[i])));
                }
                Ok((height, width, data.to_vec()))
            }
        }
    }
}

/// One output coordinate's two source taps and weights (PyTorch's bilinear, align_corners=False).
fn taps(out: usize, inp: usize) -> Vec<(usize, usize, f32, f32)> {
    let scale = inp as f32 / out as f32;
    (0..out)
        .map(|d| {
            let src = (scale * (d as f32 + 0.5) - 0.5).max(0.0);
            let i0 = (src as usize).min(inp - 1);
            let i1 = if i0 < inp - 1 { i0 + 1 } else { i0 };
            let l1 = src - i0 as f32;
            (i0, i1, 1.0 - l1, l1)
        })
        .collect()
}

/// Bilinear resize of `[c, h, w]` to `[c, oh, ow]`.
pub fn resize_bilinear(x: &[f32], c: usize, h: usize, w: usize, oh: usize, ow: usize) -> Vec<f32> {
    let (ty, tx) = (taps(oh, h), taps(ow, w));
    let mut out = vec![0.0; c * oh * ow];
    for ch in 0..c {
        let src = &x[ch * h * w..(ch + 1) * h * w];
        for (oy, &(y0, y1, wy0, wy1)) in ty.iter().enumerate() {
            for (ox, &(x0, x1, wx0, wx1)) in tx.iter().enumerate() {
                let v = wy0 * (wx0 * src[y0 * w + x0] + wx1 * src[y0 * w + x1])
                    + wy1 * (wx0 * src[y1 * w + x0] + wx1 * src[y1 * w + x1]);
                out[(ch * oh + oy) * ow + ox] = v;
            }
        }
    }
    out
}

/// OpenAI CLIP's per-channel pixel statistics (Qwen2.5-VL's image processor).
const CLIP_MEAN: [f32; 3] = [0.481_454_66, 0.457_827_5, 0.408_210_73];
const CLIP_STD: [f32; 3] = [0.268_629_54, 0.261_302_6, 0.275_777_1];

/// Pixels in [0, 1] of `[3, …]` → the tower's input, in place.
fn normalise(x: &mut [f32], norm: PixelNorm) {
    let plane = x.len() / 3;
    for (c, ch) in x.chunks_exact_mut(plane.max(1)).enumerate().take(3) {
        for v in ch {
            *v = match norm {
                PixelNorm::SignedUnit => *v * 2.0 - 1.0,
                PixelNorm::ClipMeanStd => (*v - CLIP_MEAN[c]) / CLIP_STD[c],
            };
        }
    }
}

/// A frame → the tower's `[3, size, size]` input, as the family prepares it: resized (bilinear,
/// half-pixel centres, aspect kept) and padded black as `padding` says, then normalised.
pub fn prepare(frame: &Frame, size: usize, padding: Padding, norm: PixelNorm) -> Result<Vec<f32>> {
    let (h, w, x) = frame.to_chw()?;
    if h == size && w == size {
        let mut x = x;
        normalise(&mut x, norm);
        return Ok(x);
    }
    // Python: ratio = max(w / W, h / H); resized = int(h / ratio), in f64.
    let ratio = (w as f64 / size as f64).max(h as f64 / size as f64);
    let rh = ((h as f64 / ratio) as usize).clamp(1, size);
    let rw = ((w as f64 / ratio) as usize).clamp(1, size);
    let mut r = resize_bilinear(&x, 3, h, w, rh, rw);
    if padding == Padding::Centered {
        r.iter_mut().for_each(|v| *v = v.clamp(0.0, 1.0));
    }
    let (top, left) = match padding {
        Padding::LeftTop => (size - rh, size - rw),
        Padding::Centered => ((size - rh) / 2, (size - rw) / 2),
    };
    // Pad with 0 in [0, 1].
    let mut out = vec![0.0; 3 * size * size];
    for c in 0..3 {
        for y in 0..rh {
            for xx in 0..rw {
                out[(c * size + top + y) * size + left + xx] = r[(c * rh + y) * rw + xx];
            }
        }
    }
    normalise(&mut out, norm);
    Ok(out)
}

/// The image an absent camera gets (all −1; its mask is off).
pub fn empty(size: usize) -> Vec<f32> {
    vec![-1.0; 3 * size * size]
}
