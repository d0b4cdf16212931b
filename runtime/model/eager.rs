//! [`Ops`] on the kernels' CPU twins: every operation runs at once, in f32 storage with the twins'
//! f64 accumulation. Slow and exact: the oracle the GPU plan is tested against.

use super::ops::{Attention, HostTensor, Linear, Norm, Ops, Shaped, View};
use crate::error::{Error, Result};
use crate::kernels::attention::{attention_ref, AttentionCpu, ViewCpu};
use crate::kernels::embed::{gather_into_ref, im2col_ref, pixel_shuffle_ref};
use crate::kernels::linear::linear_ref;
use crate::kernels::norm::{norm_ref, ModulationCpu};
use crate::kernels::rope::rope_ref_axes;
use crate::kernels::LevelTableCpu;

/// The CPU-twin implementation of [`Ops`].
#[derive(Clone, Copy, Debug, Default)]
pub struct Eager;

/// A RoPE table on the host: the twin computes cos/sin directly, so only the frequencies' base.
#[derive(Clone, Copy, Debug)]
pub struct HostRope {
    theta: f32,
    head_dim: usize,
    axes: usize,
}

fn cpu_view<'a>(v: &View<'a, Eager>) -> ViewCpu<'a> {
    ViewCpu {
        data: &v.tensor.data,
        offset: v.offset,
        stride: v.stride,
    }
}

impl Ops for Eager {
    type T = HostTensor;
    type Idx = Vec<u32>;
    type Rope = HostRope;

    fn zeros(&mut self, shape: &[usize]) -> Result<HostTensor> {
        Ok(HostTensor::new(shape, vec![0.0; shape.iter().product()]))
    }

    fn constant(&mut self, data: &[f32], shape: &[usize]) -> Result<HostTensor> {
        if data.len() != shape.iter().product::<usize>() {
            return Err(Error::Input(format!(
                "{} values do not fill shape {shape:?}",
                data.len()
            )));
        }
        Ok(HostTensor::new(shape, data.to_vec()))
    }

    fn indices(&mut self, data: &[u32]) -> Result<Vec<u32>> {
        Ok(data.to_vec())
    }

    fn linear(&mut self, a: Linear<'_, Self>, out: &mut HostTensor) -> Result<()> {
        let k = a.w.cols();
        let m = a.x.rows();
        // A column window is the twin's contiguous copy of those columns.
        let window;
        let x: &[f32] = match a.x_cols {
            Some((offset, width)) => {
                let stride = a.x.cols();
                window = (0..m)
                    .flat_map(|r| a.x.data[r * stride + offset..r * stride + offset + width].iter())
                    .copied()
                    .collect::<Vec<f32>>();
                &window
            }
            None => &a.x.data,
        };
        fn table<'a>(l: super::ops::Levels<'a, Eager>) -> LevelTableCpu<'a> {
            LevelTableCpu {
                table: &l.table.data,
                levels: l.levels,
                row_stride: l.row_stride,
                col_offset: l.col_offset,
            }
        }
        linear_ref(
            x,
            &a.w.data,
            a.bias.map(|b| &b.data[..]),
            m,
            k,
            a.epilogue,
            a.gate.map(table),
            a.level_bias.map(table),
            &mut out.data,
        );
        Ok(())
    }

    fn norm(&mut self, a: Norm<'_, Self>) -> Result<HostTensor> {
        let d = a.x.cols();
        let data = norm_ref(
            &a.x.data,
            d,
            a.kind,
            a.weight_mode,
            a.weight.map(|w| &w.data[..]),
            a.bias.map(|b| &b.data[..]),
            a.modulation.map(|m| ModulationCpu {
                table: &m.table.data,
                levels: m.levels,
                row_stride: m.row_stride,
                scale_offset: m.scale_offset,
                shift_offset: m.shift_offset,
            }),
            a.eps,
        );
        Ok(HostTensor::new(&a.x.shape, data))
    }

    fn rope_table(
        &mut self,
        theta: f32,
        head_dim: usize,
        axes: usize,
        _max: usize,
    ) -> Result<HostRope> {
        Ok(HostRope {
            theta,
            head_dim,
            axes,
        })
    }

    fn rope(
        &mut self,
        x: &mut HostTensor,
        positions: &Vec<u32>,
        table: &HostRope,
        n_heads: usize,
    ) -> Result<()> {
        let stride = x.cols();
        rope_ref_axes(
            &mut x.data,
            stride,
            positions,
            table.axes,
            table.theta,
            table.head_dim,
            0..n_heads,
            0,
        );
        Ok(())
    }

    fn attention(&mut self, a: Attention<'_, Self>, out: &mut HostTensor) -> Result<()> {
        attention_ref(
            &AttentionCpu {
                q: cpu_view(&a.q),
                prefix_k: a.prefix_k.as_ref().map(cpu_view),
                prefix_v: a.prefix_v.as_ref().map(cpu_view),
                suffix_k: a.suffix_k.as_ref().map(cpu_view),
                suffix_v: a.suffix_v.as_ref().map(cpu_view),
                shape: a.shape,
            },
            &mut out.data,
        );
        Ok(())
    }

    fn gather(
        &mut self,
        ids: &Vec<u32>,
        table: &HostTensor,
        scale: f32,
        accumulate: bool,
        out: &mut HostTensor,
    ) -> Result<()> {
        let dim = table.cols();
        gather_into_ref(ids, &table.data, dim, scale, accumulate, &mut out.data);
        Ok(())
    }

    fn im2col(&mut self, image: &HostTensor, patch: usize) -> Result<HostTensor> {
        let (c, h, w) = (image.shape[0], image.shape[1], image.shape[2]);
        let data = im2col_ref(&image.data, c, h, w, patch);
        let n = (h / patch) * (w / patch);
        Ok(HostTensor::new(&[n, c * patch * patch], data))
    }

    fn pixel_shuffle(&mut self, x: &HostTensor, scale: usize) -> Result<HostTensor> {
        let (seq, dim) = (x.rows(), x.cols());
        let data = pixel_shuffle_ref(&x.data, seq, dim, scale);
        Ok(HostTensor::new(
            &[seq / (scale * scale), dim * scale * scale],
            data,
        ))
    }

    fn reshape(&mut self, x: &HostTensor, shape: &[usize]) -> Result<HostTensor> {
        if shape.iter().product::<usize>() != x.data.len() {
            return Err(Error::Input(format!(
                "cannot reshape {:?} to {shape:?}",
                x.shape
            )));
        }
        Ok(HostTensor::new(shape, x.data.clone()))
    }
}
