//! Arrays as a surface hands them over, before anything is decided about them: an element type,
//! a shape and little-endian bytes ([`RawArray`]), or a loose number ([`Scalar`]). The wheel
//! (numpy), `predict` (safetensors) and `serve` (msgpack-numpy) each adapt their tensors into
//! this form; [`super::lerobot`] decodes them, with one rule for every conversion to f32:
//! - floats keep their value (rounded to f32), but NaN, ±Inf and finite values beyond f32's
//!   range are refused, the last with the value itself (`1e300`, not `inf`);
//! - integers and bools are taken only when f32 holds them exactly (every integer up to 2^24
//!   does; larger ones only on f32's grid), otherwise refused naming the element and its value.

use crate::error::{Error, Result};
use std::borrow::Cow;

/// An element type any of the three surfaces can carry.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Dtype {
    /// One byte, 0 or 1.
    Bool,
    /// `uint8`.
    U8,
    /// `int8`.
    I8,
    /// `uint16`.
    U16,
    /// `int16`.
    I16,
    /// `uint32`.
    U32,
    /// `int32`.
    I32,
    /// `uint64`.
    U64,
    /// `int64`.
    I64,
    /// `float16`.
    F16,
    /// `bfloat16`.
    BF16,
    /// `float32`.
    F32,
    /// `float64`.
    F64,
}

impl Dtype {
    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            Dtype::Bool | Dtype::U8 | Dtype::I8 => 1,
            Dtype::U16 | Dtype::I16 | Dtype::F16 | Dtype::BF16 => 2,
            Dtype::U32 | Dtype::I32 | Dtype::F32 => 4,
            Dtype::U64 | Dtype::I64 | Dtype::F64 => 8,
        }
    }

    /// Whether it is a float type.
    pub fn is_float(self) -> bool {
        matches!(self, Dtype::F16 | Dtype::BF16 | Dtype::F32 | Dtype::F64)
    }

    /// numpy's name for it (`float32`, `uint8`…), which errors use on every surface.
    pub fn name(self) -> &'static str {
        match self {
            Dtype::Bool => "bool",
            Dtype::U8 => "uint8",
            Dtype::I8 => "int8",
            Dtype::U16 => "uint16",
            Dtype::I16 => "int16",
            Dtype::U32 => "uint32",
            Dtype::I32 => "int32",
            Dtype::U64 => "uint64",
            Dtype::I64 => "int64",
            Dtype::F16 => "float16",
            Dtype::BF16 => "bfloat16",
            Dtype::F32 => "float32",
            Dtype::F64 => "float64",
        }
    }

    /// The type numpy calls `name` (`"float32"`, `"uint8"`…), if it is one of these.
    pub fn from_name(name: &str) -> Option<Dtype> {
        [
            Dtype::Bool,
            Dtype::U8,
            Dtype::I8,
            Dtype::U16,
            Dtype::I16,
            Dtype::U32,
            Dtype::I32,
            Dtype::U64,
            Dtype::I64,
            Dtype::F16,
            Dtype::BF16,
            Dtype::F32,
            Dtype::F64,
        ]
        .into_iter()
        .find(|d| d.name() == name)
    }
}

/// One number as a surface holds it, before it is converted.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Scalar {
    /// A bool (1 or 0).
    Bool(bool),
    /// A signed integer.
    Int(i64),
    /// An unsigned integer (all of `u64`: 2⁶⁴ − 1 must not read as −1).
    UInt(u64),
    /// A float (an f32 widened exactly).
    Float(f64),
}

impl std::fmt::Display for Scalar {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match *self {
            Scalar::Bool(b) => write!(f, "{b}"),
            Scalar::Int(v) => write!(f, "{v}"),
            Scalar::UInt(v) => write!(f, "{v}"),
            // Exponent form past f32's range, so 1e300 reads as itself.
            Scalar::Float(v) if v.is_finite() && v.abs() > f32::MAX as f64 => write!(f, "{v:e}"),
            Scalar::Float(v) => write!(f, "{v}"),
        }
    }
}

/// Whether f32 holds `v` exactly (compared in i128, so 2⁶³ and 2⁶⁴ cannot pass by saturation).
fn int_fits_f32(v: i128) -> bool {
    (v as f32) as i128 == v
}

impl Scalar {
    /// The value as f32, exactly for integers, or an error naming `key`, element `i` and the value.
    pub fn to_f32(self, key: &str, i: usize) -> Result<f32> {
        let refuse = |why: &str| Err(Error::Input(format!("`{key}` element {i} is {self}{why}")));
        match self {
            Scalar::Bool(b) => Ok(f32::from(u8::from(b))),
            Scalar::Int(v) if int_fits_f32(v as i128) => Ok(v as f32),
            Scalar::UInt(v) if int_fits_f32(v as i128) => Ok(v as f32),
            Scalar::Int(_) | Scalar::UInt(_) => refuse(
                ", an integer f32 cannot hold exactly (beyond 2^24 only multiples of f32's spacing are)",
            ),
            Scalar::Float(v) if v.is_nan() || v.is_infinite() => refuse(""),
            Scalar::Float(v) if v.abs() > f32::MAX as f64 => {
                refuse(", beyond f32's range (±3.4e38)")
            }
            Scalar::Float(v) => Ok(v as f32),
        }
    }

    /// The value as an exact integer (floats only when integral), else `None`.
    pub fn to_i128(self) -> Option<i128> {
        match self {
            Scalar::Bool(b) => Some(i128::from(b)),
            Scalar::Int(v) => Some(v as i128),
            Scalar::UInt(v) => Some(v as i128),
            Scalar::Float(v) if v.fract() == 0.0 && v.abs() < 1e38 => Some(v as i128),
            Scalar::Float(_) => None,
        }
    }
}

/// An array as a surface hands it over: its element type, its dims (C order) and its
/// little-endian bytes, borrowed where the surface's memory allows.
#[derive(Clone, Debug)]
pub struct RawArray<'a> {
    /// Element type.
    pub dtype: Dtype,
    /// Dims.
    pub shape: Cow<'a, [usize]>,
    /// `shape.product() · dtype.size()` little-endian bytes.
    pub bytes: Cow<'a, [u8]>,
}

impl<'a> RawArray<'a> {
    /// An array over `bytes`, checked to hold exactly `shape`'s elements; `key` names it in the
    /// error.
    pub fn new(
        key: &str,
        dtype: Dtype,
        shape: impl Into<Cow<'a, [usize]>>,
        bytes: impl Into<Cow<'a, [u8]>>,
    ) -> Result<RawArray<'a>> {
        let (shape, bytes) = (shape.into(), bytes.into());
        let need = shape
            .iter()
            .try_fold(dtype.size(), |acc, &d| acc.checked_mul(d));
        if need != Some(bytes.len()) {
            return Err(Error::Input(format!(
                "`{key}` is {} {:?} in {} bytes; that shape needs {}",
                dtype.name(),
                shape,
                bytes.len(),
                need.map_or("more than fits in memory".into(), |n| n.to_string())
            )));
        }
        Ok(RawArray {
            dtype,
            shape,
            bytes,
        })
    }

    /// A 1-D f32 array of `values` (loose numbers a surface converted with [`Scalar::to_f32`]).
    pub fn from_f32s(values: &[f32]) -> RawArray<'static> {
        RawArray {
            dtype: Dtype::F32,
            shape: Cow::Owned(vec![values.len()]),
            bytes: Cow::Owned(bytemuck::cast_slice(values).to_vec()),
        }
    }

    /// Elements.
    pub fn len(&self) -> usize {
        self.bytes.len() / self.dtype.size()
    }

    /// Whether it has no elements.
    pub fn is_empty(&self) -> bool {
        self.bytes.is_empty()
    }

    /// Element `i`, as stored.
    pub fn get(&self, i: usize) -> Scalar {
        let n = self.dtype.size();
        let b = &self.bytes[i * n..(i + 1) * n];
        let le8 = || u64::from_le_bytes(b.try_into().expect("8 bytes"));
        match self.dtype {
            Dtype::Bool => Scalar::Bool(b[0] != 0),
            Dtype::U8 => Scalar::UInt(b[0].into()),
            Dtype::I8 => Scalar::Int((b[0] as i8).into()),
            Dtype::U16 => Scalar::UInt(u16::from_le_bytes([b[0], b[1]]).into()),
            Dtype::I16 => Scalar::Int(i16::from_le_bytes([b[0], b[1]]).into()),
            Dtype::U32 => Scalar::UInt(u32::from_le_bytes([b[0], b[1], b[2], b[3]]).into()),
            Dtype::I32 => Scalar::Int(i32::from_le_bytes([b[0], b[1], b[2], b[3]]).into()),
            Dtype::U64 => Scalar::UInt(le8()),
            Dtype::I64 => Scalar::Int(le8() as i64),
            Dtype::F16 => Scalar::Float(half::f16::from_le_bytes([b[0], b[1]]).to_f64()),
            Dtype::BF16 => Scalar::Float(half::bf16::from_le_bytes([b[0], b[1]]).to_f64()),
            Dtype::F32 => Scalar::Float(f32::from_le_bytes([b[0], b[1], b[2], b[3]]).into()),
            Dtype::F64 => Scalar::Float(f64::from_le_bytes(b.try_into().expect("8 bytes"))),
        }
    }

    /// The elements as f32 by the module's rule (integers exactly, floats finite and in range);
    /// `key` names the array in errors.
    pub fn to_f32(&self, key: &str) -> Result<Cow<'_, [f32]>> {
        RawArray {
            dtype: self.dtype,
            shape: Cow::Borrowed(&self.shape[..]),
            bytes: Cow::Borrowed(&self.bytes[..]),
        }
        .into_f32(key)
    }

    /// [`RawArray::to_f32`], keeping the borrow: aligned f32 bytes are read in place.
    pub fn into_f32(self, key: &str) -> Result<Cow<'a, [f32]>> {
        if self.dtype != Dtype::F32 {
            return (0..self.len())
                .map(|i| self.get(i).to_f32(key, i))
                .collect::<Result<Vec<f32>>>()
                .map(Cow::Owned);
        }
        let unaligned = |b: &[u8]| -> Vec<f32> {
            b.chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect()
        };
        let values: Cow<'a, [f32]> = match self.bytes {
            Cow::Borrowed(b) => match bytemuck::try_cast_slice(b) {
                Ok(v) => Cow::Borrowed(v),
                // Unaligned (a msgpack bin, a safetensors offset): one copy.
                Err(_) => Cow::Owned(unaligned(b)),
            },
            Cow::Owned(b) => Cow::Owned(unaligned(&b)),
        };
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(Error::Input(format!(
                "`{key}` element {i} is {}",
                values[i]
            )));
        }
        Ok(values)
    }

    /// The dims without a leading batch of 1 when there is one beyond `rank` (LeRobot's batches
    /// carry one); a larger batch is refused, naming `key`.
    pub fn unbatched(&self, key: &str, rank: usize) -> Result<&[usize]> {
        match &self.shape[..] {
            [1, rest @ ..] if rest.len() == rank => Ok(rest),
            [b, rest @ ..] if rest.len() == rank => Err(Error::Input(format!(
                "`{key}` has a batch of {b}: flashvla decodes one observation at a time"
            ))),
            s => Ok(s),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn arr(dtype: Dtype, bytes: Vec<u8>) -> RawArray<'static> {
        let n = bytes.len() / dtype.size();
        RawArray::new("x", dtype, vec![n], bytes).unwrap()
    }

    #[test]
    fn integers_convert_exactly_or_are_refused_with_their_value() {
        let u = arr(
            Dtype::U64,
            [u64::MAX, 1 << 24, 7].map(u64::to_le_bytes).concat(),
        );
        let e = u.to_f32("observation.state").unwrap_err().to_string();
        assert!(
            e.contains("`observation.state` element 0 is 18446744073709551615"),
            "{e}"
        );
        let ok = arr(
            Dtype::U64,
            [1u64 << 40, 16_777_216].map(u64::to_le_bytes).concat(),
        );
        assert_eq!(&ok.to_f32("s").unwrap()[..], &[2f32.powi(40), 16_777_216.0]);
        let odd = arr(Dtype::I32, 16_777_217i32.to_le_bytes().to_vec());
        assert!(odd
            .to_f32("s")
            .unwrap_err()
            .to_string()
            .contains("16777217"));
        let neg = arr(Dtype::I64, i64::MIN.to_le_bytes().to_vec());
        assert_eq!(neg.to_f32("s").unwrap()[0], -(2f32.powi(63)));
        let max = arr(Dtype::I64, i64::MAX.to_le_bytes().to_vec());
        assert!(max.to_f32("s").is_err(), "2^63 - 1 is not 2^63");
        let b = arr(Dtype::Bool, vec![1, 0]);
        assert_eq!(&b.to_f32("s").unwrap()[..], &[1.0, 0.0]);
    }

    #[test]
    fn floats_out_of_f32_range_are_reported_with_their_value() {
        let a = arr(Dtype::F64, [0.5f64, 1e300].map(f64::to_le_bytes).concat());
        let e = a.to_f32("observation.state").unwrap_err().to_string();
        assert!(e.contains("element 1 is 1e300, beyond f32's range"), "{e}");
        let n = arr(Dtype::F32, f32::NAN.to_le_bytes().to_vec());
        assert!(n
            .to_f32("s")
            .unwrap_err()
            .to_string()
            .contains("element 0 is NaN"));
        let h = arr(Dtype::F16, half::f16::from_f32(0.25).to_le_bytes().to_vec());
        assert_eq!(h.to_f32("s").unwrap()[0], 0.25);
    }

    #[test]
    fn a_shape_that_does_not_match_the_bytes_is_refused_by_name() {
        let e = RawArray::new("noise", Dtype::F32, vec![2, 3], vec![0u8; 20])
            .unwrap_err()
            .to_string();
        assert!(e.contains("`noise` is float32 [2, 3] in 20 bytes; that shape needs 24"));
        assert!(RawArray::new("n", Dtype::F64, vec![usize::MAX, 2], vec![]).is_err());
    }
}
