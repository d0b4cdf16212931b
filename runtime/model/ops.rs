//! The small interface the policy's forward pass is written against ([`super::forward`]): the
//! kernel families as operations on tensors. Two implementations:
//!
//! - [`super::eager::Eager`] runs each operation at once on the kernels' CPU twins (the oracle);
//! - `plan::recorder::Recorder` builds each operation's GPU dispatch into the step plan, to be
//!   replayed every tick.
//!
//! The operations mirror the launchers one to one, so the CPU twin stays an oracle of the
//! *kernels*: the forward pass decides what runs, each implementation only how.

use crate::error::Result;
pub use crate::gpu::Stage;
use crate::kernels::attention::AttentionShape;
use crate::kernels::linear::Epilogue;
use crate::kernels::norm::{NormKind, WeightMode};

/// Anything with a row-major shape.
pub trait Shaped {
    /// The dims, outermost first.
    fn shape(&self) -> &[usize];
    /// Rows of the last dimension.
    fn rows(&self) -> usize {
        let s = self.shape();
        s[..s.len().saturating_sub(1)].iter().product()
    }
    /// Elements in a row (the last dimension).
    fn cols(&self) -> usize {
        *self.shape().last().unwrap_or(&1)
    }
}

impl Shaped for crate::gpu::Tensor {
    fn shape(&self) -> &[usize] {
        &self.shape
    }
}

pub use crate::weights::HostTensor;

impl Shaped for HostTensor {
    fn shape(&self) -> &[usize] {
        &self.shape
    }
}

/// A per-token lookup into a table of per-noise-level rows: token `m` reads
/// `table[levels[m] * row_stride + col_offset + n]` (FiLM/adaRMS gates, folded biases).
pub struct Levels<'a, O: Ops + ?Sized> {
    /// `[levels, row_stride]`.
    pub table: &'a O::T,
    /// One level index per token.
    pub levels: &'a O::Idx,
    /// Values per level row.
    pub row_stride: usize,
    /// Where this lookup's columns start in a row.
    pub col_offset: usize,
}

impl<O: Ops + ?Sized> Clone for Levels<'_, O> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<O: Ops + ?Sized> Copy for Levels<'_, O> {}

/// `out = epilogue(x·Wᵀ + b)`: the linear kernel's arguments.
pub struct Linear<'a, O: Ops + ?Sized> {
    /// `[M, K]`, or a column window of wider rows (`x_cols`).
    pub x: &'a O::T,
    /// Read columns `offset..offset + K` of each row of `x`: `(offset, K)`.
    pub x_cols: Option<(usize, usize)>,
    /// `[N, K]` (`[2N, K]` for GLU epilogues).
    pub w: &'a O::T,
    /// `[N]` (`[2N]`).
    pub bias: Option<&'a O::T>,
    /// What happens to the accumulator.
    pub epilogue: Epilogue,
    /// The gated residual's gate.
    pub gate: Option<Levels<'a, O>>,
    /// A per-token bias added before the epilogue.
    pub level_bias: Option<Levels<'a, O>>,
}

impl<'a, O: Ops + ?Sized> Linear<'a, O> {
    /// `x·Wᵀ (+ b)` with `epilogue`, nothing else.
    pub fn new(x: &'a O::T, w: &'a O::T, bias: Option<&'a O::T>, epilogue: Epilogue) -> Self {
        Linear {
            x,
            x_cols: None,
            w,
            bias,
            epilogue,
            gate: None,
            level_bias: None,
        }
    }
}

/// FiLM/adaRMS modulation `y·(1 + scale) + shift`, scale and shift looked up per token.
pub struct Modulation<'a, O: Ops + ?Sized> {
    /// `[levels, row_stride]`.
    pub table: &'a O::T,
    /// One level index per token.
    pub levels: &'a O::Idx,
    /// Values per level row.
    pub row_stride: usize,
    /// Column of the scale block.
    pub scale_offset: usize,
    /// Column of the shift block.
    pub shift_offset: usize,
}

/// The norm kernel's arguments.
pub struct Norm<'a, O: Ops + ?Sized> {
    /// `[M, D]`.
    pub x: &'a O::T,
    /// RMS or Layer.
    pub kind: NormKind,
    /// How the gain applies.
    pub weight_mode: WeightMode,
    /// `[D]` gain.
    pub weight: Option<&'a O::T>,
    /// `[D]` bias (LayerNorm).
    pub bias: Option<&'a O::T>,
    /// Per-token modulation.
    pub modulation: Option<Modulation<'a, O>>,
    /// Added to the variance.
    pub eps: f32,
}

/// One attention operand: head `h` of row `t` starts at `offset + t·stride + h·head_dim`.
pub struct View<'a, O: Ops + ?Sized> {
    /// The tensor read as flat storage.
    pub tensor: &'a O::T,
    /// Element offset of head 0 in a row.
    pub offset: usize,
    /// Elements between rows.
    pub stride: usize,
}

impl<O: Ops + ?Sized> Clone for View<'_, O> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<O: Ops + ?Sized> Copy for View<'_, O> {}

/// The attention kernel's arguments.
pub struct Attention<'a, O: Ops + ?Sized> {
    /// Queries.
    pub q: View<'a, O>,
    /// Prefix keys and values (required when the shape has a prefix).
    pub prefix_k: Option<View<'a, O>>,
    /// See `prefix_k`.
    pub prefix_v: Option<View<'a, O>>,
    /// Suffix keys and values (required when the shape's queries see suffix keys).
    pub suffix_k: Option<View<'a, O>>,
    /// See `suffix_k`.
    pub suffix_v: Option<View<'a, O>>,
    /// Extents and mask.
    pub shape: AttentionShape,
}

/// The kernel families as operations. Outputs are allocated by the implementation (`-> T`) or
/// updated in place (`out: &mut T`, for residual epilogues and preallocated buffers).
pub trait Ops {
    /// An f32 tensor.
    type T: Shaped;
    /// A u32 tensor (token ids, positions, noise-level indices).
    type Idx;
    /// A RoPE cos/sin table.
    type Rope;

    /// Names the part of the pass (and the layer) the next operations belong to, until the next
    /// call. The step plan labels its dispatches with it (for profiles); eager ops ignore it.
    fn stage(&mut self, _stage: Stage) {}

    /// A zero-filled tensor.
    fn zeros(&mut self, shape: &[usize]) -> Result<Self::T>;
    /// A tensor holding `data`.
    fn constant(&mut self, data: &[f32], shape: &[usize]) -> Result<Self::T>;
    /// A u32 tensor holding `data`.
    fn indices(&mut self, data: &[u32]) -> Result<Self::Idx>;

    /// The linear kernel into `out`.
    fn linear(&mut self, a: Linear<'_, Self>, out: &mut Self::T) -> Result<()>;
    /// The norm kernel, into a new tensor.
    fn norm(&mut self, a: Norm<'_, Self>) -> Result<Self::T>;
    /// The cos/sin of `max_positions` positions on each of `axes` position axes (1: one
    /// position per row; 2: Qwen2.5-VL's vision (h, w), [`crate::kernels::rope::RopeTable::sectioned`]).
    fn rope_table(
        &mut self,
        theta: f32,
        head_dim: usize,
        axes: usize,
        max_positions: usize,
    ) -> Result<Self::Rope>;
    /// RoPE on the first `n_heads` heads of every row of `x`, in place; `positions` holds the
    /// table's `axes` positions per row.
    fn rope(
        &mut self,
        x: &mut Self::T,
        positions: &Self::Idx,
        table: &Self::Rope,
        n_heads: usize,
    ) -> Result<()>;
    /// The attention kernel into `out` (`[queries, heads · head_dim]`, fully written).
    fn attention(&mut self, a: Attention<'_, Self>, out: &mut Self::T) -> Result<()>;
    /// `out[m] (+)= table[ids[m]] · scale`; ids past the table give (add) zeros.
    fn gather(
        &mut self,
        ids: &Self::Idx,
        table: &Self::T,
        scale: f32,
        accumulate: bool,
        out: &mut Self::T,
    ) -> Result<()>;
    /// `[C, H, W]` → patch rows `[(H/p)·(W/p), C·p·p]`.
    fn im2col(&mut self, image: &Self::T, patch: usize) -> Result<Self::T>;
    /// Idefics3's pixel shuffle of a square token grid.
    fn pixel_shuffle(&mut self, x: &Self::T, scale: usize) -> Result<Self::T>;
    /// The same row-major values under another shape of the same size, sharing storage where
    /// the implementation can (Qwen2.5-VL's merger reads `merge²` consecutive rows as one).
    fn reshape(&mut self, x: &Self::T, shape: &[usize]) -> Result<Self::T>;
}

/// `a` into a new zeroed `[rows of x, n]` tensor.
pub fn linear_new<O: Ops + ?Sized>(o: &mut O, a: Linear<'_, O>, n: usize) -> Result<O::T> {
    let mut out = o.zeros(&[a.x.rows(), n])?;
    o.linear(a, &mut out)?;
    Ok(out)
}
