//! [`Ops`] recorded into the GPU step plan: each operation validates its launch and appends its
//! dispatch to a list, allocating its outputs once. Lists are taken per phase and replayed.

use crate::error::Result;
use crate::gpu::{Dispatch, Gpu, Stage, Tensor};
use crate::kernels::attention::{self, View as KView};
use crate::kernels::linear::{self, LinearPath};
use crate::kernels::rope::{self, RopeTable};
use crate::kernels::{embed, norm, LevelTable};
use crate::model::ops::{Attention, Levels, Linear, Norm, Ops, View};

/// Records dispatches on one device.
pub(crate) struct Recorder<'g> {
    gpu: &'g Gpu,
    list: Vec<Dispatch>,
    /// The stage the forward pass last named: every dispatch recorded is labelled with it.
    stage: Stage,
    /// Every tensor the recording allocated: the dispatches bind their buffers, and holding the
    /// tensors keeps the device's memory accounting honest while they live.
    keep: Vec<Tensor>,
}

impl<'g> Recorder<'g> {
    pub(crate) fn new(gpu: &'g Gpu) -> Self {
        Recorder {
            gpu,
            list: Vec::new(),
            stage: Stage::default(),
            keep: Vec::new(),
        }
    }

    /// The dispatches recorded since the last take.
    pub(crate) fn take(&mut self) -> Vec<Dispatch> {
        std::mem::take(&mut self.list)
    }

    /// The tensors allocated so far.
    pub(crate) fn into_keep(self) -> Vec<Tensor> {
        self.keep
    }

    fn push(&mut self, mut d: Dispatch) {
        d.stage = self.stage;
        for pre in &mut d.pre {
            pre.stage = self.stage;
        }
        self.list.push(d);
    }

    fn alloc(&mut self, t: Tensor) -> Tensor {
        self.keep.push(t.clone());
        t
    }
}

fn table<'a>(l: Levels<'a, Recorder<'_>>) -> LevelTable<'a> {
    LevelTable {
        table: l.table,
        levels: l.levels,
        row_stride: l.row_stride,
        col_offset: l.col_offset,
    }
}

fn view<'a>(v: View<'a, Recorder<'_>>) -> KView<'a> {
    KView {
        tensor: v.tensor,
        offset: v.offset,
        stride: v.stride,
    }
}

impl Ops for Recorder<'_> {
    type T = Tensor;
    type Idx = Tensor;
    type Rope = RopeTable;

    fn stage(&mut self, stage: Stage) {
        self.stage = stage;
    }

    fn zeros(&mut self, shape: &[usize]) -> Result<Tensor> {
        let t = self.gpu.zeros(shape)?;
        Ok(self.alloc(t))
    }

    fn constant(&mut self, data: &[f32], shape: &[usize]) -> Result<Tensor> {
        let t = self.gpu.upload(data, shape)?;
        Ok(self.alloc(t))
    }

    fn indices(&mut self, data: &[u32]) -> Result<Tensor> {
        let t = self.gpu.upload_u32(data, &[data.len()])?;
        Ok(self.alloc(t))
    }

    fn linear(&mut self, a: Linear<'_, Self>, out: &mut Tensor) -> Result<()> {
        let d = linear::linear(
            self.gpu,
            &linear::Linear {
                x: a.x,
                w: a.w,
                bias: a.bias,
                out,
                epilogue: a.epilogue,
                gate: a.gate.map(table),
                level_bias: a.level_bias.map(table),
                x_cols: a.x_cols,
            },
            LinearPath::Auto,
        )?;
        self.push(d);
        Ok(())
    }

    fn norm(&mut self, a: Norm<'_, Self>) -> Result<Tensor> {
        let out = self.zeros(&a.x.shape)?;
        let d = norm::norm(
            self.gpu,
            &norm::Norm {
                x: a.x,
                out: &out,
                kind: a.kind,
                weight_mode: a.weight_mode,
                weight: a.weight,
                bias: a.bias,
                modulation: a.modulation.map(|m| norm::Modulation {
                    table: m.table,
                    levels: m.levels,
                    row_stride: m.row_stride,
                    scale_offset: m.scale_offset,
                    shift_offset: m.shift_offset,
                }),
                eps: a.eps,
            },
        )?;
        self.push(d);
        Ok(out)
    }

    fn rope_table(
        &mut self,
        theta: f32,
        head_dim: usize,
        axes: usize,
        max: usize,
    ) -> Result<RopeTable> {
        let t = RopeTable::sectioned(self.gpu, theta, head_dim, axes, max)?;
        self.keep.push(t.cos_sin.clone());
        Ok(t)
    }

    fn rope(
        &mut self,
        x: &mut Tensor,
        positions: &Tensor,
        table: &RopeTable,
        n_heads: usize,
    ) -> Result<()> {
        let d = rope::rope(
            self.gpu,
            &rope::Rope {
                x,
                positions,
                table,
                n_rows: x.shape[0],
                head_dim: table.head_dim,
                n_heads,
                head_start: 0,
                col_offset: 0,
            },
        )?;
        self.push(d);
        Ok(())
    }

    fn attention(&mut self, a: Attention<'_, Self>, out: &mut Tensor) -> Result<()> {
        let d = attention::attention(
            self.gpu,
            &attention::Attention {
                q: view(a.q),
                prefix_k: a.prefix_k.map(view),
                prefix_v: a.prefix_v.map(view),
                suffix_k: a.suffix_k.map(view),
                suffix_v: a.suffix_v.map(view),
                out,
                shape: a.shape,
            },
        )?;
        self.push(d);
        Ok(())
    }

    fn gather(
        &mut self,
        ids: &Tensor,
        table: &Tensor,
        scale: f32,
        accumulate: bool,
        out: &mut Tensor,
    ) -> Result<()> {
        let d = embed::gather_into(self.gpu, ids, table, scale, out, accumulate)?;
        self.push(d);
        Ok(())
    }

    fn im2col(&mut self, image: &Tensor, patch: usize) -> Result<Tensor> {
        let (c, h, w) = (image.shape[0], image.shape[1], image.shape[2]);
        let out = self.zeros(&[(h / patch) * (w / patch), c * patch * patch])?;
        let d = embed::im2col(self.gpu, image, patch, &out)?;
        self.push(d);
        Ok(out)
    }

    fn pixel_shuffle(&mut self, x: &Tensor, scale: usize) -> Result<Tensor> {
        let (seq, dim) = (x.shape[0], x.shape[1]);
        let out = self.zeros(&[seq / (scale * scale), dim * scale * scale])?;
        let d = embed::pixel_shuffle(self.gpu, x, scale, &out)?;
        self.push(d);
        Ok(out)
    }

    fn reshape(&mut self, x: &Tensor, shape: &[usize]) -> Result<Tensor> {
        let cols = *shape.last().unwrap_or(&1);
        if shape.iter().product::<usize>() != x.numel()
            || x.row_stride != x.shape[x.shape.len() - 1]
        {
            return Err(crate::Error::launch(
                "reshape",
                format!(
                    "cannot view {:?} (row stride {}) as {shape:?}",
                    x.shape, x.row_stride
                ),
            ));
        }
        Ok(Tensor {
            shape: shape.to_vec(),
            row_stride: cols,
            ..x.clone()
        })
    }
}
