//! Tensors on the device: a storage buffer plus the shape and element type the launchers check.

use super::Gpu;
use crate::error::{Error, Result};
use half::{bf16, f16};
use std::sync::Arc;
use wgpu::util::DeviceExt;

/// Element type of a tensor's storage. Activations are always `F32`; weights may be 16-bit.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum DType {
    F32,
    /// IEEE half, read natively by kernels on adapters with `SHADER_F16`.
    F16,
    /// bfloat16 packed two per u32 (low half = even element): readable on every adapter.
    Bf16,
    U32,
}

impl DType {
    pub fn size(self) -> usize {
        match self {
            DType::F32 | DType::U32 => 4,
            DType::F16 | DType::Bf16 => 2,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            DType::F32 => "f32",
            DType::F16 => "f16",
            DType::Bf16 => "bf16",
            DType::U32 => "u32",
        }
    }
    /// Rounds `x` to this storage type and back, as a kernel reading it would see it.
    pub fn round(self, x: f32) -> f32 {
        match self {
            DType::F16 => f16::from_f32(x).to_f32(),
            DType::Bf16 => bf16::from_f32(x).to_f32(),
            _ => x,
        }
    }
}

/// A tensor resident on the GPU. Row-major; the last dimension may be stored with padding
/// (`row_stride ≥ shape.last()`), which weights use so that vec4 loads never straddle rows.
#[derive(Clone, Debug)]
pub struct Tensor {
    pub buffer: Arc<TrackedBuffer>,
    pub shape: Vec<usize>,
    pub dtype: DType,
    /// Elements between the starts of consecutive rows (of the last dimension).
    pub row_stride: usize,
}

/// A storage buffer counted in its device's [`MemoryStats`] while it lives.
#[derive(Debug)]
pub struct TrackedBuffer {
    buffer: wgpu::Buffer,
    bytes: u64,
    stats: Arc<MemoryStats>,
}

impl std::ops::Deref for TrackedBuffer {
    type Target = wgpu::Buffer;
    fn deref(&self) -> &wgpu::Buffer {
        &self.buffer
    }
}

impl PartialEq for TrackedBuffer {
    fn eq(&self, other: &Self) -> bool {
        self.buffer == other.buffer
    }
}

impl Drop for TrackedBuffer {
    fn drop(&mut self) {
        self.stats
            .live
            .fetch_sub(self.bytes, std::sync::atomic::Ordering::Relaxed);
    }
}

/// Bytes of storage tensors (weights and activations) a device holds now, and the most it has
/// held at once. Uniforms and readback staging buffers (a few KiB) are not counted.
#[derive(Debug, Default)]
pub struct MemoryStats {
    live: std::sync::atomic::AtomicU64,
    peak: std::sync::atomic::AtomicU64,
}

impl MemoryStats {
    pub fn live(&self) -> u64 {
        self.live.load(std::sync::atomic::Ordering::Relaxed)
    }
    pub fn peak(&self) -> u64 {
        self.peak.load(std::sync::atomic::Ordering::Relaxed)
    }
    /// Starts a new peak measurement from what is live now.
    pub fn reset_peak(&self) {
        self.peak
            .store(self.live(), std::sync::atomic::Ordering::Relaxed);
    }
    fn add(&self, bytes: u64) {
        use std::sync::atomic::Ordering::Relaxed;
        let now = self.live.fetch_add(bytes, Relaxed) + bytes;
        self.peak.fetch_max(now, Relaxed);
    }
}

fn round_up(x: usize, m: usize) -> usize {
    x.div_ceil(m) * m
}

impl Tensor {
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }
    pub fn rows(&self) -> usize {
        let last = *self.shape.last().unwrap_or(&1);
        if last == 0 {
            0
        } else {
            self.numel() / last
        }
    }
    pub fn cols(&self) -> usize {
        *self.shape.last().unwrap_or(&1)
    }
    pub fn bytes(&self) -> u64 {
        self.buffer.size()
    }
    /// `[d0, d1, ...]` for error messages.
    pub fn shape_str(&self) -> String {
        format!("{:?}", self.shape)
    }
}

fn usage() -> wgpu::BufferUsages {
    wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST
}

/// Buffers may not be empty and must be 4-byte multiples; round small ones up.
fn storage_bytes(mut bytes: Vec<u8>) -> Vec<u8> {
    let n = round_up(bytes.len().max(16), 16);
    bytes.resize(n, 0);
    bytes
}

impl Gpu {
    fn make_buffer(&self, label: &str, bytes: Vec<u8>) -> Result<Arc<TrackedBuffer>> {
        let bytes = storage_bytes(bytes);
        if bytes.len() as u64 > self.device.limits().max_buffer_size {
            return Err(Error::Gpu {
                context: format!("allocating {label}"),
                message: format!(
                    "{} bytes exceeds the adapter's max_buffer_size {}",
                    bytes.len(),
                    self.device.limits().max_buffer_size
                ),
            });
        }
        let buf = self.scoped(label, || {
            self.device
                .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                    label: Some(label),
                    contents: &bytes,
                    usage: usage(),
                })
        })?;
        self.note_queued_write();
        let n = bytes.len() as u64;
        self.memory.add(n);
        Ok(Arc::new(TrackedBuffer {
            buffer: buf,
            bytes: n,
            stats: self.memory.clone(),
        }))
    }

    /// An f32 activation tensor holding `data` (row-major, no padding).
    pub fn upload(&self, data: &[f32], shape: &[usize]) -> Result<Tensor> {
        check_len(data.len(), shape)?;
        Ok(Tensor {
            buffer: self.make_buffer("tensor", bytemuck::cast_slice(data).to_vec())?,
            shape: shape.to_vec(),
            dtype: DType::F32,
            row_stride: *shape.last().unwrap_or(&1),
        })
    }

    pub fn upload_u32(&self, data: &[u32], shape: &[usize]) -> Result<Tensor> {
        check_len(data.len(), shape)?;
        Ok(Tensor {
            buffer: self.make_buffer("u32 tensor", bytemuck::cast_slice(data).to_vec())?,
            shape: shape.to_vec(),
            dtype: DType::U32,
            row_stride: *shape.last().unwrap_or(&1),
        })
    }

    /// A zero-filled f32 tensor.
    pub fn zeros(&self, shape: &[usize]) -> Result<Tensor> {
        let n: usize = shape.iter().product();
        self.upload(&vec![0.0; n], shape)
    }

    /// A weight matrix `[rows, cols]` (or any shape; the last dim is the row) stored as `dtype`,
    /// with rows padded with zeros to a multiple of 4 elements so kernels can load vec4s.
    pub fn upload_weight(&self, data: &[f32], shape: &[usize], dtype: DType) -> Result<Tensor> {
        check_len(data.len(), shape)?;
        let cols = *shape.last().unwrap_or(&1);
        let rows = if cols == 0 { 0 } else { data.len() / cols };
        let stride = round_up(cols.max(1), 4);
        let mut padded = vec![0f32; rows * stride];
        for r in 0..rows {
            padded[r * stride..r * stride + cols].copy_from_slice(&data[r * cols..(r + 1) * cols]);
        }
        let bytes: Vec<u8> = match dtype {
            DType::F32 => bytemuck::cast_slice(&padded).to_vec(),
            DType::F16 => {
                if !self.caps.f16 {
                    return Err(Error::Launch {
                        kernel: "upload_weight",
                        message: format!(
                            "f16 weights need SHADER_F16, which {} does not offer; use bf16",
                            self.info.name
                        ),
                    });
                }
                let h: Vec<f16> = padded.iter().map(|&x| f16::from_f32(x)).collect();
                bytemuck::cast_slice(&h).to_vec()
            }
            DType::Bf16 => {
                let h: Vec<bf16> = padded.iter().map(|&x| bf16::from_f32(x)).collect();
                bytemuck::cast_slice(&h).to_vec()
            }
            DType::U32 => {
                return Err(Error::Input("weights cannot be u32".into()));
            }
        };
        Ok(Tensor {
            buffer: self.make_buffer("weight", bytes)?,
            shape: shape.to_vec(),
            dtype,
            row_stride: stride,
        })
    }

    /// Copies a tensor back to the host as f32 (padding stripped). Waits for queued work.
    pub fn read(&self, t: &Tensor) -> Result<Vec<f32>> {
        let raw = self.read_bytes(&t.buffer)?;
        let (rows, cols) = (t.rows(), t.cols());
        let get = |i: usize| -> f32 {
            match t.dtype {
                DType::F32 => f32::from_le_bytes(raw[4 * i..4 * i + 4].try_into().unwrap()),
                DType::U32 => u32::from_le_bytes(raw[4 * i..4 * i + 4].try_into().unwrap()) as f32,
                DType::F16 => f16::from_le_bytes([raw[2 * i], raw[2 * i + 1]]).to_f32(),
                DType::Bf16 => bf16::from_le_bytes([raw[2 * i], raw[2 * i + 1]]).to_f32(),
            }
        };
        let mut out = Vec::with_capacity(rows * cols);
        for r in 0..rows {
            for c in 0..cols {
                out.push(get(r * t.row_stride + c));
            }
        }
        Ok(out)
    }

    pub fn read_u32(&self, t: &Tensor) -> Result<Vec<u32>> {
        let raw = self.read_bytes(&t.buffer)?;
        Ok(bytemuck::cast_slice::<u8, u32>(&raw[..t.numel() * 4]).to_vec())
    }

    /// Overwrites an f32 tensor's contents (same length) through the queue.
    pub fn write(&self, t: &Tensor, data: &[f32]) -> Result<()> {
        if t.dtype != DType::F32 || data.len() != t.numel() || t.row_stride != t.cols() {
            return Err(Error::Input(format!(
                "write: {} values into a {} tensor of shape {}",
                data.len(),
                t.dtype.name(),
                t.shape_str()
            )));
        }
        self.write_buffer(&t.buffer, 0, bytemuck::cast_slice(data));
        Ok(())
    }

    pub(crate) fn read_bytes(&self, buf: &wgpu::Buffer) -> Result<Vec<u8>> {
        let size = buf.size();
        let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut enc = self
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: None });
        enc.copy_buffer_to_buffer(buf, 0, &staging, 0, size);
        let idx = self.submit([enc.finish()]);
        let slice = staging.slice(..);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.wait(idx)?;
        rx.recv()
            .map_err(|e| Error::Gpu {
                context: "readback".into(),
                message: e.to_string(),
            })?
            .map_err(|e| Error::Gpu {
                context: "readback".into(),
                message: e.to_string(),
            })?;
        let out = slice
            .get_mapped_range()
            .map_err(|e| Error::Gpu {
                context: "readback".into(),
                message: format!("{e:?}"),
            })?
            .to_vec();
        staging.unmap();
        Ok(out)
    }
}

fn check_len(len: usize, shape: &[usize]) -> Result<()> {
    let n: usize = shape.iter().product();
    if n != len {
        return Err(Error::Input(format!(
            "{len} values do not fill shape {shape:?} ({n} elements)"
        )));
    }
    Ok(())
}
