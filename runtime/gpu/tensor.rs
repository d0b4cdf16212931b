//! Tensors on the device: a storage buffer (or, for weight matrices on CPU adapters, a texture)
//! plus the shape and element type the launchers check.

use super::Gpu;
use crate::error::{Error, Result};
use half::{bf16, f16};
use std::sync::Arc;
use wgpu::util::DeviceExt;

/// Element type of a tensor's storage. Activations are always `F32`; weights may be 16-bit.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum DType {
    /// 32-bit float.
    F32,
    /// IEEE half, read natively by kernels on adapters with `SHADER_F16`.
    F16,
    /// bfloat16 packed two per u32 (low half = even element): readable on every adapter.
    Bf16,
    /// 32-bit unsigned integer (ids, positions, levels).
    U32,
}

impl DType {
    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            DType::F32 | DType::U32 => 4,
            DType::F16 | DType::Bf16 => 2,
        }
    }
    /// `f32`, `f16`, `bf16` or `u32`.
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
    /// The storage buffer. For a texture-backed weight ([`Tensor::texture`]) a 16-byte
    /// placeholder: kernels bind the texture, and [`crate::kernels`] refuses the placeholder.
    pub buffer: Arc<TrackedBuffer>,
    /// The dims, outermost first.
    pub shape: Vec<usize>,
    /// The element type in storage.
    pub dtype: DType,
    /// Elements between the starts of consecutive rows (of the last dimension).
    pub row_stride: usize,
    /// Where a weight matrix lives in a texture instead of `buffer` (see [`WeightStorage`]).
    pub texture: Option<Arc<WeightTexture>>,
}

/// Where [`Gpu::upload_weight`] puts a weight matrix.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum WeightStorage {
    /// A storage buffer, rows padded to 8 elements: what GPUs read fastest.
    Buffer,
    /// A read-only `rgba32uint` storage texture ([`WeightTexture`]): what CPU adapters read
    /// fastest. lavapipe (Mesa 22–23) loads a storage buffer at a per-lane address in a loop
    /// over the SIMD lanes with a bounds-check branch per lane and component, while an image load
    /// is straight-line vector code; the tiled GEMM runs about twice as fast with its weights in a
    /// texture (README, "Kernels").
    Texture,
}

impl WeightStorage {
    /// `buffer` or `texture`.
    pub fn name(self) -> &'static str {
        match self {
            WeightStorage::Buffer => "buffer",
            WeightStorage::Texture => "texture",
        }
    }
    /// `buffer` or `texture`, any case.
    pub fn parse(s: &str) -> Option<WeightStorage> {
        match s.to_ascii_lowercase().as_str() {
            "buffer" => Some(WeightStorage::Buffer),
            "texture" => Some(WeightStorage::Texture),
            _ => None,
        }
    }
}

/// A weight matrix `[rows, K]` in a 2-D array texture of `rgba32uint` texels, each holding 16
/// bytes of one row: 8 bf16/f16 values or 4 f32 values, low half first.
///
/// Rows are blocked by 8: texel `t` of row `r` sits at `x = 8·t + r % 8` on texture line
/// `r / 8`, so the 8 rows one lane of the tiled GEMM owns are 128 contiguous bytes at each K step,
/// and a row's texture line and layer do not change along K: a kernel finds them once per row and
/// steps `x` by 8. (lavapipe turns every image load into vector address arithmetic and bounds
/// checks; loads that share a line and layer value share that part of the work.)
/// Lines go into one layer when they fit the height limit, else into layers of `2^h_log2` lines
/// (shifts and masks: vector integer division is slow on CPU adapters); `h_log2` is 31 for one
/// layer, so `line >> h_log2` is 0 there. The linear texel order,
/// [`WeightTexture::texel_index`], is the order of the texture's bytes.
#[derive(Debug)]
pub struct WeightTexture {
    /// Kept with its view (the storage the view reads).
    pub(crate) _texture: wgpu::Texture,
    pub(crate) view: wgpu::TextureView,
    /// 16-byte texels per row.
    pub row_texels: u32,
    /// Log2 of the lines per layer (31: one layer).
    pub h_log2: u32,
    bytes: u64,
    stats: Arc<MemoryStats>,
}

impl WeightTexture {
    /// The linear texel index of texel `t` of row `r` (see the type's docs).
    pub fn texel_index(row_texels: usize, r: usize, t: usize) -> usize {
        ((r / 8) * row_texels + t) * 8 + r % 8
    }
    /// Bytes of device memory it holds.
    pub fn bytes(&self) -> u64 {
        self.bytes
    }
    /// What a kernel needs to find texels besides the row: `h_log2` (0 for a buffer).
    pub(crate) fn h_log2_of(t: Option<&WeightTexture>) -> u32 {
        t.map_or(0, |t| t.h_log2)
    }
}

impl Drop for WeightTexture {
    fn drop(&mut self) {
        self.stats
            .live
            .fetch_sub(self.bytes, std::sync::atomic::Ordering::Relaxed);
    }
}

/// The extent of a [`WeightTexture`] for `row_blocks` blocks of 8 rows, `row_texels` texels per
/// row: `(width, height, layers, h_log2)`. `None` when a line (`8 · row_texels` texels) is wider
/// than the limit or the layers run out.
pub(crate) fn texture_extent(
    row_blocks: usize,
    row_texels: usize,
    max_dim: u32,
    max_layers: u32,
) -> Option<(u32, u32, u32, u32)> {
    let width = 8 * row_texels.max(1);
    let lines = row_blocks.max(1);
    if width > max_dim as usize {
        return None;
    }
    if lines <= max_dim as usize {
        return Some((width as u32, lines as u32, 1, 31));
    }
    let h_log2 = 31 - max_dim.leading_zeros();
    let layers = lines.div_ceil(1 << h_log2);
    (layers <= max_layers as usize).then_some((width as u32, 1 << h_log2, layers as u32, h_log2))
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
    /// Bytes held now.
    pub fn live(&self) -> u64 {
        self.live.load(std::sync::atomic::Ordering::Relaxed)
    }
    /// The most held at once since the last reset.
    pub fn peak(&self) -> u64 {
        self.peak.load(std::sync::atomic::Ordering::Relaxed)
    }
    /// Starts a new peak measurement from what is live now.
    pub fn reset_peak(&self) {
        self.peak
            .store(self.live(), std::sync::atomic::Ordering::Relaxed);
    }
    pub(crate) fn add(&self, bytes: u64) {
        use std::sync::atomic::Ordering::Relaxed;
        let now = self.live.fetch_add(bytes, Relaxed) + bytes;
        self.peak.fetch_max(now, Relaxed);
    }
}

fn round_up(x: usize, m: usize) -> usize {
    x.div_ceil(m) * m
}

impl Tensor {
    /// Elements.
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }
    /// Rows of the last dimension.
    pub fn rows(&self) -> usize {
        let last = *self.shape.last().unwrap_or(&1);
        self.numel().checked_div(last).unwrap_or(0)
    }
    /// Elements per row (the last dimension).
    pub fn cols(&self) -> usize {
        *self.shape.last().unwrap_or(&1)
    }
    /// Bytes of device memory behind the tensor (its texture for a texture-backed weight).
    pub fn bytes(&self) -> u64 {
        match &self.texture {
            Some(t) => t.bytes,
            None => self.buffer.size(),
        }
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
            texture: None,
        })
    }

    /// A u32 tensor holding `data` (ids, positions, levels).
    pub fn upload_u32(&self, data: &[u32], shape: &[usize]) -> Result<Tensor> {
        check_len(data.len(), shape)?;
        Ok(Tensor {
            buffer: self.make_buffer("u32 tensor", bytemuck::cast_slice(data).to_vec())?,
            shape: shape.to_vec(),
            dtype: DType::U32,
            row_stride: *shape.last().unwrap_or(&1),
            texture: None,
        })
    }

    /// A zero-filled f32 tensor.
    pub fn zeros(&self, shape: &[usize]) -> Result<Tensor> {
        let n: usize = shape.iter().product();
        self.upload(&vec![0.0; n], shape)
    }

    /// A weight matrix `[rows, cols]` (or any shape; the last dim is the row) stored as `dtype`,
    /// where this device keeps weights ([`Gpu::weight_storage`]), or in a buffer when its rows
    /// are too long for a texture line here (16384 texels on lavapipe: K > 16384 for 16-bit
    /// weights, K > 8192 for f32). Every reader of weights takes either.
    pub fn upload_weight(&self, data: &[f32], shape: &[usize], dtype: DType) -> Result<Tensor> {
        let storage = match self.weight_storage() {
            WeightStorage::Texture if self.weight_texture_extent(shape, dtype).is_err() => {
                WeightStorage::Buffer
            }
            s => s,
        };
        self.upload_weight_as(data, shape, dtype, storage)
    }

    /// The [`WeightTexture`] extent (see [`texture_extent`]) of a weight of this shape and
    /// dtype on this device, or why it does not fit.
    fn weight_texture_extent(&self, shape: &[usize], dtype: DType) -> Result<(u32, u32, u32, u32)> {
        let cols = *shape.last().unwrap_or(&1);
        let rows = shape
            .iter()
            .product::<usize>()
            .checked_div(cols)
            .unwrap_or(0);
        // Rows padded to 8 elements (as upload_weight_as pads them), 16 bytes per texel.
        let row_texels = round_up(cols.max(1), 8) * dtype.size() / 16;
        let lim = self.device.limits();
        texture_extent(
            rows.div_ceil(8),
            row_texels,
            lim.max_texture_dimension_2d,
            lim.max_texture_array_layers,
        )
        .ok_or_else(|| Error::Gpu {
            context: "allocating a weight texture".into(),
            message: format!(
                "a {rows}×{cols} {} matrix needs lines of {} texels in {} lines; this device \
                 allows {} texels per line and {} layers of that many lines (use \
                 FLASHVLA_WEIGHTS=buffer)",
                dtype.name(),
                8 * row_texels,
                rows.div_ceil(8),
                lim.max_texture_dimension_2d,
                lim.max_texture_array_layers
            ),
        })
    }

    /// [`Gpu::upload_weight`] into the given storage. Buffer rows are zero-padded to a multiple of
    /// 8 elements (two vec4 loads per K step never straddle rows); texture rows to whole texels.
    pub fn upload_weight_as(
        &self,
        data: &[f32],
        shape: &[usize],
        dtype: DType,
        storage: WeightStorage,
    ) -> Result<Tensor> {
        check_len(data.len(), shape)?;
        if dtype == DType::U32 {
            return Err(Error::Input("weights cannot be u32".into()));
        }
        if dtype == DType::F16 && !self.caps.f16 {
            return Err(Error::Launch {
                kernel: "upload_weight",
                message: format!(
                    "f16 weights need SHADER_F16, which {} does not offer; use bf16",
                    self.info.name
                ),
            });
        }
        let cols = *shape.last().unwrap_or(&1);
        let rows = data.len().checked_div(cols).unwrap_or(0);
        let stride = round_up(cols.max(1), 8);
        let mut padded = vec![0f32; rows * stride];
        for r in 0..rows {
            padded[r * stride..r * stride + cols].copy_from_slice(&data[r * cols..(r + 1) * cols]);
        }
        let bytes: Vec<u8> = match dtype {
            DType::F16 => {
                let h: Vec<f16> = padded.iter().map(|&x| f16::from_f32(x)).collect();
                bytemuck::cast_slice(&h).to_vec()
            }
            DType::Bf16 => {
                let h: Vec<bf16> = padded.iter().map(|&x| bf16::from_f32(x)).collect();
                bytemuck::cast_slice(&h).to_vec()
            }
            _ => bytemuck::cast_slice(&padded).to_vec(),
        };
        if storage == WeightStorage::Buffer {
            return Ok(Tensor {
                buffer: self.make_buffer("weight", bytes)?,
                shape: shape.to_vec(),
                dtype,
                row_stride: stride,
                texture: None,
            });
        }
        // Texture: rows of `stride` elements are whole texels (stride is a multiple of 8).
        let vpt = 16 / dtype.size();
        let row_texels = stride / vpt;
        let (w, h, layers, h_log2) = self.weight_texture_extent(shape, dtype)?;
        let (w, h) = (w as usize, h as usize);
        let mut tex_bytes = vec![0u8; w * h * layers as usize * 16];
        for r in 0..rows {
            for t in 0..row_texels {
                let l = WeightTexture::texel_index(row_texels, r, t);
                let src = (r * stride + t * vpt) * dtype.size();
                tex_bytes[l * 16..l * 16 + 16].copy_from_slice(&bytes[src..src + 16]);
            }
        }
        let extent = wgpu::Extent3d {
            width: w as u32,
            height: h as u32,
            depth_or_array_layers: layers,
        };
        let texture = self.scoped("weight texture", || {
            let texture = self.device.create_texture(&wgpu::TextureDescriptor {
                label: Some("weight"),
                size: extent,
                mip_level_count: 1,
                sample_count: 1,
                dimension: wgpu::TextureDimension::D2,
                format: wgpu::TextureFormat::Rgba32Uint,
                usage: wgpu::TextureUsages::STORAGE_BINDING | wgpu::TextureUsages::COPY_DST,
                view_formats: &[],
            });
            self.queue.write_texture(
                wgpu::TexelCopyTextureInfo {
                    texture: &texture,
                    mip_level: 0,
                    origin: wgpu::Origin3d::ZERO,
                    aspect: wgpu::TextureAspect::All,
                },
                &tex_bytes,
                wgpu::TexelCopyBufferLayout {
                    offset: 0,
                    bytes_per_row: Some((w * 16) as u32),
                    rows_per_image: Some(h as u32),
                },
                extent,
            );
            texture
        })?;
        self.settle_storage_texture(&texture, wgpu::TextureUses::STORAGE_READ_ONLY);
        let view = texture.create_view(&wgpu::TextureViewDescriptor {
            dimension: Some(wgpu::TextureViewDimension::D2Array),
            ..Default::default()
        });
        let n = tex_bytes.len() as u64;
        self.memory.add(n);
        Ok(Tensor {
            buffer: self.make_buffer("weight placeholder", Vec::new())?,
            shape: shape.to_vec(),
            dtype,
            row_stride: stride,
            texture: Some(Arc::new(WeightTexture {
                _texture: texture,
                view,
                row_texels: row_texels as u32,
                h_log2,
                bytes: n,
                stats: self.memory.clone(),
            })),
        })
    }

    /// Copies a tensor back to the host as f32 (padding stripped). Waits for queued work (native
    /// targets; in the browser use [`Gpu::read_async`]).
    pub fn read(&self, t: &Tensor) -> Result<Vec<f32>> {
        check_readable(t)?;
        let raw = self.read_bytes(&t.buffer)?;
        Ok(decode(t, &raw))
    }

    /// [`Gpu::read`], awaited instead of blocked on: every target, the browser included.
    pub async fn read_async(&self, t: &Tensor) -> Result<Vec<f32>> {
        check_readable(t)?;
        let (staging, idx) = self.stage_readback(&t.buffer);
        self.map_read(staging.slice(..), idx).await?;
        let raw = mapped_bytes(&staging)?;
        Ok(decode(t, &raw))
    }

    /// Copies a u32 tensor back to the host. Waits for queued work.
    pub fn read_u32(&self, t: &Tensor) -> Result<Vec<u32>> {
        let raw = self.read_bytes(&t.buffer)?;
        Ok(bytemuck::cast_slice::<u8, u32>(&raw[..t.numel() * 4]).to_vec())
    }

    /// Overwrites an f32 tensor's contents (same length) through the queue.
    pub fn write(&self, t: &Tensor, data: &[f32]) -> Result<()> {
        if t.dtype != DType::F32
            || data.len() != t.numel()
            || t.row_stride != t.cols()
            || t.texture.is_some()
        {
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

    /// A mappable copy of `buf`, submitted.
    fn stage_readback(&self, buf: &wgpu::Buffer) -> (wgpu::Buffer, wgpu::SubmissionIndex) {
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
        (staging, idx)
    }

    pub(crate) fn read_bytes(&self, buf: &wgpu::Buffer) -> Result<Vec<u8>> {
        let (staging, idx) = self.stage_readback(buf);
        self.map_read_blocking(staging.slice(..), idx)?;
        mapped_bytes(&staging)
    }
}

fn check_readable(t: &Tensor) -> Result<()> {
    if t.texture.is_some() {
        return Err(Error::Input(format!(
            "read: the {} weight {} lives in a texture; read back buffers only",
            t.dtype.name(),
            t.shape_str()
        )));
    }
    Ok(())
}

/// The raw bytes of `t`'s buffer as f32, row padding stripped.
fn decode(t: &Tensor, raw: &[u8]) -> Vec<f32> {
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
    out
}

/// A mapped staging buffer's bytes; unmaps it.
fn mapped_bytes(staging: &wgpu::Buffer) -> Result<Vec<u8>> {
    let out = staging
        .slice(..)
        .get_mapped_range()
        .map_err(|e| Error::Gpu {
            context: "readback".into(),
            message: format!("{e:?}"),
        })?
        .to_vec();
    staging.unmap();
    Ok(out)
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn texture_extent_puts_a_row_block_on_each_line() {
        // (row blocks, row texels, max dim, max layers) → (width, height, layers, h_log2).
        // One layer whenever the lines fit: exactly as many lines as row blocks.
        assert_eq!(texture_extent(256, 90, 16384, 256), Some((720, 256, 1, 31)));
        assert_eq!(texture_extent(1, 1, 16384, 256), Some((8, 1, 1, 31)));
        assert_eq!(texture_extent(0, 0, 16384, 256), Some((8, 1, 1, 31)));
        // K = 16384 bf16: a line of 16384 texels, the widest lavapipe allows.
        assert_eq!(
            texture_extent(256, 2048, 16384, 256),
            Some((16384, 256, 1, 31))
        );
        assert_eq!(texture_extent(256, 2049, 16384, 256), None);
        // More lines than the height limit: layers of 2^h_log2 lines, the last one partly used.
        assert_eq!(
            texture_extent(20_000, 4, 8192, 256),
            Some((32, 8192, 3, 13))
        );
        // A height limit that is not a power of two: layers of the power of two below it.
        assert_eq!(
            texture_extent(20_000, 4, 10_000, 256),
            Some((32, 8192, 3, 13))
        );
        // Out of layers.
        assert_eq!(texture_extent(20_000, 4, 8192, 2), None);
    }
}
