//! safetensors float decoding, shared by checkpoints, statistics files and `predict` inputs.

use half::{bf16, f16};

/// Little-endian safetensors bytes of a float dtype as f32 (exact for f16/bf16/f32; f64 rounds);
/// `None` for non-float dtypes. The one decoder checkpoints, stats files and `predict` inputs share.
pub fn decode_floats(dtype: safetensors::Dtype, b: &[u8]) -> Option<Vec<f32>> {
    Some(match dtype {
        safetensors::Dtype::F32 => b
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
        safetensors::Dtype::F64 => b
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")) as f32)
            .collect(),
        safetensors::Dtype::BF16 => b
            .chunks_exact(2)
            .map(|c| bf16::from_le_bytes([c[0], c[1]]).to_f32())
            .collect(),
        safetensors::Dtype::F16 => b
            .chunks_exact(2)
            .map(|c| f16::from_le_bytes([c[0], c[1]]).to_f32())
            .collect(),
        _ => return None,
    })
}
