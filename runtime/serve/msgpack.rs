//! openpi's msgpack-numpy convention over `rmpv` values.
//!
//! An ndarray travels as a 4-entry map whose keys are msgpack **bin** (not str): `__ndarray__` →
//! true, `data` → the raw C-order bytes, `dtype` → a numpy descriptor (`"<f4"`, `"|u1"`…),
//! `shape` → array of ints. A numpy scalar is `{__npgeneric__: true, data: number, dtype}`.
//! Decoding accepts str keys too (other clients are less careful); encoding always writes bin,
//! which is what openpi's decoder matches.

use crate::error::{Error, Result};
use crate::preprocess::raw::{Dtype, RawArray, Scalar};
use rmpv::Value;
use std::borrow::Cow;

/// Nesting beyond this is refused while decoding (a hostile frame cannot blow the stack).
pub const MAX_DEPTH: usize = 32;

/// Most dims an ndarray may have (numpy's own limit is 64).
pub const MAX_NDIM: usize = 32;

/// [`decode`], after checking that the frame holds at most `max_elements` values (every map
/// key and value, array item and scalar counts one). The count walks the bytes without building
/// anything, so a frame of 60 MiB of nils costs nothing but the walk, where building it would
/// take 2.7 GB.
pub fn decode_with_budget(bytes: &[u8], max_elements: usize) -> Result<Value> {
    count_elements(bytes, max_elements)?;
    decode(bytes)
}

/// The number of msgpack values in `bytes` (one top-level value), refusing more than
/// `max_elements`, nesting deeper than [`MAX_DEPTH`], and lengths that run past the end.
pub fn count_elements(bytes: &[u8], max_elements: usize) -> Result<usize> {
    use rmp::Marker;
    let bad = |m: String| Error::Request(format!("the frame is not valid msgpack: {m}"));
    let mut pos = 0usize;
    let mut count = 0usize;
    // Values still to read at each open container level; the frame is one value.
    let mut stack: Vec<usize> = vec![1];
    let take = |pos: &mut usize, n: usize| -> Result<usize> {
        let start = *pos;
        let end = start
            .checked_add(n)
            .filter(|&e| e <= bytes.len())
            .ok_or_else(|| {
                bad(format!(
                    "a value at byte {start} runs past the end of the frame"
                ))
            })?;
        *pos = end;
        Ok(start)
    };
    let be = |b: &[u8]| b.iter().fold(0usize, |acc, &x| (acc << 8) | x as usize);
    while let Some(top) = stack.last_mut() {
        if *top == 0 {
            stack.pop();
            continue;
        }
        *top -= 1;
        count += 1;
        if count > max_elements {
            return Err(Error::Request(format!(
                "the frame holds more than {max_elements} msgpack values (send arrays as msgpack-numpy ndarrays; --max-elements)"
            )));
        }
        let at = take(&mut pos, 1)?;
        let marker = Marker::from_u8(bytes[at]);
        let len_of = |pos: &mut usize, n: usize| -> Result<usize> {
            let s = take(pos, n)?;
            Ok(be(&bytes[s..s + n]))
        };
        // (bytes to skip, values inside)
        let (skip, inner) = match marker {
            Marker::FixPos(_) | Marker::FixNeg(_) | Marker::Null | Marker::True | Marker::False => {
                (0, 0)
            }
            Marker::U8 | Marker::I8 => (1, 0),
            Marker::U16 | Marker::I16 => (2, 0),
            Marker::U32 | Marker::I32 | Marker::F32 => (4, 0),
            Marker::U64 | Marker::I64 | Marker::F64 => (8, 0),
            Marker::FixStr(n) => (n as usize, 0),
            Marker::Str8 | Marker::Bin8 => (len_of(&mut pos, 1)?, 0),
            Marker::Str16 | Marker::Bin16 => (len_of(&mut pos, 2)?, 0),
            Marker::Str32 | Marker::Bin32 => (len_of(&mut pos, 4)?, 0),
            Marker::FixArray(n) => (0, n as usize),
            Marker::Array16 => (0, len_of(&mut pos, 2)?),
            Marker::Array32 => (0, len_of(&mut pos, 4)?),
            Marker::FixMap(n) => (0, 2 * n as usize),
            Marker::Map16 => (0, 2 * len_of(&mut pos, 2)?),
            Marker::Map32 => (0, 2 * len_of(&mut pos, 4)?),
            Marker::FixExt1 => (2, 0),
            Marker::FixExt2 => (3, 0),
            Marker::FixExt4 => (5, 0),
            Marker::FixExt8 => (9, 0),
            Marker::FixExt16 => (17, 0),
            Marker::Ext8 => (len_of(&mut pos, 1)? + 1, 0),
            Marker::Ext16 => (len_of(&mut pos, 2)? + 1, 0),
            Marker::Ext32 => (len_of(&mut pos, 4)? + 1, 0),
            Marker::Reserved => return Err(bad(format!("byte {at} is the reserved marker 0xc1"))),
        };
        take(&mut pos, skip)?;
        if inner > 0 {
            // Every value takes at least one byte: a container claiming more than the frame
            // has left is refused before it is walked.
            if inner > bytes.len() - pos {
                return Err(bad(format!(
                    "a container at byte {at} claims {inner} values, more than the {} bytes left",
                    bytes.len() - pos
                )));
            }
            if stack.len() > MAX_DEPTH {
                return Err(bad(format!("nesting deeper than {MAX_DEPTH}")));
            }
            stack.push(inner);
        }
    }
    if pos != bytes.len() {
        return Err(Error::Request(format!(
            "the frame holds {} bytes after its msgpack value",
            bytes.len() - pos
        )));
    }
    Ok(count)
}

/// Decodes one msgpack value (nesting bounded by [`MAX_DEPTH`]); trailing bytes are an error.
pub fn decode(bytes: &[u8]) -> Result<Value> {
    let mut rd = bytes;
    let v = rmpv::decode::read_value_with_max_depth(&mut rd, MAX_DEPTH)
        .map_err(|e| Error::Request(format!("the frame is not valid msgpack: {e}")))?;
    if !rd.is_empty() {
        return Err(Error::Request(format!(
            "the frame holds {} bytes after its msgpack value",
            rd.len()
        )));
    }
    Ok(v)
}

/// Encodes one msgpack value.
pub fn encode(v: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, v).expect("writing to a Vec cannot fail");
    out
}

/// The element types the server reads. Numpy descriptors are `<kind><bytes>` with a byte-order
/// prefix; big-endian data is refused rather than silently misread.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NpDtype {
    /// `<f2`.
    F16,
    /// `<f4`.
    F32,
    /// `<f8`.
    F64,
    /// `|u1`.
    U8,
    /// `|i1`.
    I8,
    /// `<u2`.
    U16,
    /// `<i2`.
    I16,
    /// `<u4`.
    U32,
    /// `<i4`.
    I32,
    /// `<u8`.
    U64,
    /// `<i8`.
    I64,
    /// `|b1`.
    Bool,
}

impl NpDtype {
    /// A numpy descriptor (`<f4`, `|u1`…); big-endian is refused.
    pub fn parse(descr: &str) -> Result<NpDtype> {
        // Client text in the errors below: escaped and cut.
        let shown = super::guard::sanitize(descr, 16);
        let (order, body) = match descr.chars().next() {
            Some(c @ ('<' | '>' | '|' | '=')) => (c, &descr[1..]),
            _ => ('=', descr),
        };
        let t = match body {
            "f2" => NpDtype::F16,
            "f4" => NpDtype::F32,
            "f8" => NpDtype::F64,
            "u1" => NpDtype::U8,
            "i1" => NpDtype::I8,
            "u2" => NpDtype::U16,
            "i2" => NpDtype::I16,
            "u4" => NpDtype::U32,
            "i4" => NpDtype::I32,
            "u8" => NpDtype::U64,
            "i8" => NpDtype::I64,
            "b1" => NpDtype::Bool,
            _ => {
                return Err(Error::Request(format!(
                    "unsupported array dtype {shown:?} (numbers and bools only)"
                )))
            }
        };
        if order == '>' && t.size() > 1 {
            return Err(Error::Request(format!(
                "big-endian arrays ({shown:?}) are not supported; send little-endian"
            )));
        }
        Ok(t)
    }

    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            NpDtype::U8 | NpDtype::I8 | NpDtype::Bool => 1,
            NpDtype::F16 | NpDtype::U16 | NpDtype::I16 => 2,
            NpDtype::F32 | NpDtype::U32 | NpDtype::I32 => 4,
            NpDtype::F64 | NpDtype::U64 | NpDtype::I64 => 8,
        }
    }

    /// Whether it is a float type.
    pub fn is_float(self) -> bool {
        matches!(self, NpDtype::F16 | NpDtype::F32 | NpDtype::F64)
    }

    /// The little-endian numpy descriptor.
    pub fn descr(self) -> &'static str {
        match self {
            NpDtype::F16 => "<f2",
            NpDtype::F32 => "<f4",
            NpDtype::F64 => "<f8",
            NpDtype::U8 => "|u1",
            NpDtype::I8 => "|i1",
            NpDtype::U16 => "<u2",
            NpDtype::I16 => "<i2",
            NpDtype::U32 => "<u4",
            NpDtype::I32 => "<i4",
            NpDtype::U64 => "<u8",
            NpDtype::I64 => "<i8",
            NpDtype::Bool => "|b1",
        }
    }
}

/// A decoded array, borrowing the frame's bytes.
#[derive(Clone, Debug)]
pub struct NdArray<'a> {
    /// Element type.
    pub dtype: NpDtype,
    /// Dims.
    pub shape: Vec<usize>,
    /// Raw C-order bytes.
    pub data: &'a [u8],
}

fn key_is(k: &Value, name: &str) -> bool {
    match k {
        Value::Binary(b) => b == name.as_bytes(),
        Value::String(s) => s.as_str() == Some(name),
        _ => false,
    }
}

/// `map[name]` for a map with str or bin keys.
pub fn get<'a>(map: &'a [(Value, Value)], name: &str) -> Option<&'a Value> {
    map.iter().find(|(k, _)| key_is(k, name)).map(|(_, v)| v)
}

/// A str (or UTF-8 bin) value.
pub fn as_str(v: &Value) -> Option<&str> {
    match v {
        Value::String(s) => s.as_str(),
        Value::Binary(b) => std::str::from_utf8(b).ok(),
        _ => None,
    }
}

/// A numeric value (or `__npgeneric__` scalar, as openpi's packer sends `np.float32(…)`), as
/// stored: no integer goes through f64 on its way to the decoder's exact rule.
pub fn as_scalar(v: &Value) -> Option<Scalar> {
    match v {
        Value::F32(x) => Some(Scalar::Float((*x).into())),
        Value::F64(x) => Some(Scalar::Float(*x)),
        Value::Integer(i) => i
            .as_i64()
            .map(Scalar::Int)
            .or_else(|| i.as_u64().map(Scalar::UInt)),
        Value::Boolean(b) => Some(Scalar::Bool(*b)),
        Value::Map(m) if get(m, "__npgeneric__").is_some() => get(m, "data").and_then(as_scalar),
        _ => None,
    }
}

/// A bool, or openpi's `np.bool_` scalar (`{__npgeneric__: true, data: bool}`).
pub fn as_bool(v: &Value) -> Option<bool> {
    match v {
        Value::Boolean(b) => Some(*b),
        Value::Map(m) if get(m, "__npgeneric__").is_some() => get(m, "data").and_then(as_bool),
        _ => None,
    }
}

/// A numeric value (or `__npgeneric__` scalar) as f64.
pub fn as_number(v: &Value) -> Option<f64> {
    match v {
        Value::F32(x) => Some(*x as f64),
        Value::F64(x) => Some(*x),
        Value::Integer(i) => i.as_f64(),
        Value::Boolean(b) => Some(f64::from(u8::from(*b))),
        Value::Map(m) if get(m, "__npgeneric__").is_some() => get(m, "data").and_then(as_number),
        _ => None,
    }
}

impl<'a> NdArray<'a> {
    /// `Some` if `v` is an ndarray map (then `Err` if it is a malformed one), `None` otherwise.
    pub fn from_value(v: &'a Value, what: &str) -> Option<Result<NdArray<'a>>> {
        let m = v.as_map()?;
        get(m, "__ndarray__")?;
        Some(Self::parse(m, what))
    }

    fn parse(m: &'a [(Value, Value)], what: &str) -> Result<NdArray<'a>> {
        let bad = |msg: String| Error::Request(format!("{what}: {msg}"));
        let data = match get(m, "data") {
            Some(Value::Binary(b)) => &b[..],
            Some(_) => return Err(bad("ndarray `data` is not bytes".into())),
            None => return Err(bad("ndarray has no `data`".into())),
        };
        let descr = match get(m, "dtype") {
            Some(Value::String(s)) => s
                .as_str()
                .ok_or_else(|| bad("ndarray `dtype` is not UTF-8".into()))?,
            _ => return Err(bad("ndarray has no `dtype` string".into())),
        };
        let dtype = NpDtype::parse(descr).map_err(|e| bad(e.to_string()))?;
        let shape: Vec<usize> = match get(m, "shape") {
            Some(Value::Array(a)) if a.len() > MAX_NDIM => {
                return Err(bad(format!(
                    "ndarray has {} dims; at most {MAX_NDIM}",
                    a.len()
                )))
            }
            Some(Value::Array(a)) => a
                .iter()
                .map(|d| d.as_u64().map(|x| x as usize))
                .collect::<Option<_>>()
                .ok_or_else(|| bad("ndarray `shape` holds a non-integer".into()))?,
            _ => return Err(bad("ndarray has no `shape` array".into())),
        };
        let bytes = shape
            .iter()
            .try_fold(dtype.size(), |acc, &d| acc.checked_mul(d))
            .ok_or_else(|| bad(format!("shape {shape:?} overflows")))?;
        if bytes != data.len() {
            return Err(bad(format!(
                "shape {shape:?} of {descr} needs {bytes} bytes, `data` has {}",
                data.len()
            )));
        }
        Ok(NdArray { dtype, shape, data })
    }

    /// Elements.
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    /// Whether it has no elements.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The elements as f32 (any numeric dtype).
    pub fn to_f32(&self) -> Vec<f32> {
        let n = self.dtype.size();
        let floats = self.data.chunks_exact(n);
        match self.dtype {
            NpDtype::F16 => floats
                .map(|b| half::f16::from_le_bytes([b[0], b[1]]).to_f32())
                .collect(),
            NpDtype::F32 => floats
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect(),
            NpDtype::F64 => floats
                .map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes")) as f32)
                .collect(),
            _ => self.ints().map(|v| v as f32).collect(),
        }
    }

    /// The elements as i64, for integer dtypes only (`None` also where a uint64 exceeds it).
    pub fn to_i64(&self) -> Option<Vec<i64>> {
        if self.dtype.is_float() {
            return None;
        }
        self.ints().map(|v| i64::try_from(v).ok()).collect()
    }

    // In i128, so a uint64 past i64::MAX keeps its value (2^64 - 1 must not read as -1).
    fn ints(&self) -> impl Iterator<Item = i128> + '_ {
        let n = self.dtype.size();
        self.data.chunks_exact(n).map(|b| match self.dtype {
            NpDtype::U8 | NpDtype::Bool => b[0].into(),
            NpDtype::I8 => (b[0] as i8).into(),
            NpDtype::U16 => u16::from_le_bytes([b[0], b[1]]).into(),
            NpDtype::I16 => i16::from_le_bytes([b[0], b[1]]).into(),
            NpDtype::U32 => u32::from_le_bytes([b[0], b[1], b[2], b[3]]).into(),
            NpDtype::I32 => i32::from_le_bytes([b[0], b[1], b[2], b[3]]).into(),
            NpDtype::U64 => u64::from_le_bytes(b.try_into().expect("8 bytes")).into(),
            NpDtype::I64 => i64::from_le_bytes(b.try_into().expect("8 bytes")).into(),
            // Floats never reach here (`to_f32` and `to_i64` branch first); 0 is not read.
            NpDtype::F16 | NpDtype::F32 | NpDtype::F64 => 0,
        })
    }

    /// The array for the observation decoder ([`crate::preprocess::lerobot`]), in place.
    pub fn raw(&self) -> RawArray<'a> {
        let dtype = match self.dtype {
            NpDtype::F16 => Dtype::F16,
            NpDtype::F32 => Dtype::F32,
            NpDtype::F64 => Dtype::F64,
            NpDtype::U8 => Dtype::U8,
            NpDtype::I8 => Dtype::I8,
            NpDtype::U16 => Dtype::U16,
            NpDtype::I16 => Dtype::I16,
            NpDtype::U32 => Dtype::U32,
            NpDtype::I32 => Dtype::I32,
            NpDtype::U64 => Dtype::U64,
            NpDtype::I64 => Dtype::I64,
            NpDtype::Bool => Dtype::Bool,
        };
        RawArray {
            dtype,
            shape: Cow::Owned(self.shape.clone()),
            bytes: Cow::Borrowed(self.data),
        }
    }
}

/// An f32 ndarray value, `shape` in C order.
pub fn ndarray_f32(shape: &[usize], data: &[f32]) -> Value {
    debug_assert_eq!(shape.iter().product::<usize>(), data.len());
    ndarray_bytes(NpDtype::F32, shape, bytemuck::cast_slice(data).to_vec())
}

/// A u8 ndarray value (images).
pub fn ndarray_u8(shape: &[usize], data: &[u8]) -> Value {
    ndarray_bytes(NpDtype::U8, shape, data.to_vec())
}

fn ndarray_bytes(dtype: NpDtype, shape: &[usize], bytes: Vec<u8>) -> Value {
    let bin = |s: &str| Value::Binary(s.as_bytes().to_vec());
    Value::Map(vec![
        (bin("__ndarray__"), Value::Boolean(true)),
        (bin("data"), Value::Binary(bytes)),
        (bin("dtype"), Value::from(dtype.descr())),
        (
            bin("shape"),
            Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect()),
        ),
    ])
}

/// A str-keyed map value.
pub fn map(entries: Vec<(&str, Value)>) -> Value {
    Value::Map(
        entries
            .into_iter()
            .map(|(k, v)| (Value::from(k), v))
            .collect(),
    )
}
