//! The vision tower on the GPU: one dispatch list per tower, built once, replayed per image.
//!
//! Position embedding (gathered) + im2col · W_patchᵀ + b, then per block LayerNorm → packed
//! Q|K|V (with bias) → bidirectional attention → out_proj + residual → LayerNorm → fc1 GELU-tanh
//! → fc2 + residual; the post-LayerNorm; the connector. Same op order as
//! [`crate::model::vision::encode_ref`], its CPU twin.

use super::{Builder, GpuWeights};
use crate::error::Result;
use crate::gpu::{Gpu, Tensor};
use crate::kernels::attention::{self, View};
use crate::kernels::embed;
use crate::kernels::linear::Epilogue;
use crate::kernels::Dispatch;
use crate::model::vision::{check_image, Connector, VisionConfig};

/// A built vision tower: write an image, replay, read (or hand `output` to the prefill).
pub struct VisionEncoder {
    cfg: VisionConfig,
    image: Tensor,
    out: Tensor,
    dispatches: Vec<Dispatch>,
    _keep: Vec<Tensor>,
}

impl VisionEncoder {
    pub fn new(gpu: &Gpu, cfg: &VisionConfig, w: &GpuWeights) -> Result<VisionEncoder> {
        cfg.validate()?;
        let (d, inter, n, s) = (
            cfg.hidden_size,
            cfg.intermediate_size,
            cfg.patches(),
            cfg.image_size,
        );
        let mut b = Builder {
            gpu,
            list: Vec::new(),
        };
        let image = gpu.zeros(&[3, s, s])?;
        let cols = gpu.zeros(&[n, 3 * cfg.patch_size * cfg.patch_size])?;
        b.list
            .push(embed::im2col(gpu, &image, cfg.patch_size, &cols)?);
        let ids = gpu.upload_u32(&(0..n as u32).collect::<Vec<_>>(), &[n])?;
        let h = gpu.zeros(&[n, d])?;
        b.list.push(embed::gather(
            gpu,
            &ids,
            w.get("vision.position_embedding.weight"),
            1.0,
            &h,
        )?);
        b.lin_into(
            &cols,
            None,
            w.get("vision.patch_matrix.weight"),
            Some(w.get("vision.patch_matrix.bias")),
            Epilogue::Residual,
            None,
            None,
            &h,
        )?;
        let ln = |b: &mut Builder, x: &Tensor, name: &str| {
            b.layer_norm(
                x,
                w.get(&format!("{name}.weight")),
                w.get(&format!("{name}.bias")),
                cfg.layer_norm_eps,
            )
        };
        let shape = cfg.attention_shape();
        for l in 0..cfg.num_hidden_layers {
            let pre = format!("vision.layers.{l}");
            let x = ln(&mut b, &h, &format!("{pre}.layer_norm1"))?;
            let qkv = b.lin(
                &x,
                w.get(&format!("{pre}.self_attn.qkv.weight")),
                Some(w.get(&format!("{pre}.self_attn.qkv.bias"))),
                Epilogue::None,
                3 * d,
            )?;
            let attn = gpu.zeros(&[n, d])?;
            let view = |off| View {
                tensor: &qkv,
                offset: off,
                stride: 3 * d,
            };
            b.attention(attention::Attention {
                q: view(0),
                prefix_k: Some(view(d)),
                prefix_v: Some(view(2 * d)),
                suffix_k: None,
                suffix_v: None,
                out: &attn,
                shape,
            })?;
            b.lin_into(
                &attn,
                None,
                w.get(&format!("{pre}.self_attn.out_proj.weight")),
                Some(w.get(&format!("{pre}.self_attn.out_proj.bias"))),
                Epilogue::Residual,
                None,
                None,
                &h,
            )?;
            let x = ln(&mut b, &h, &format!("{pre}.layer_norm2"))?;
            let m = b.lin(
                &x,
                w.get(&format!("{pre}.mlp.fc1.weight")),
                Some(w.get(&format!("{pre}.mlp.fc1.bias"))),
                Epilogue::GeluTanh,
                inter,
            )?;
            b.lin_into(
                &m,
                None,
                w.get(&format!("{pre}.mlp.fc2.weight")),
                Some(w.get(&format!("{pre}.mlp.fc2.bias"))),
                Epilogue::Residual,
                None,
                None,
                &h,
            )?;
        }
        let y = ln(&mut b, &h, "vision.post_layernorm")?;
        let out_dim = cfg.connector.out_dim();
        let mut keep = vec![cols, ids, h];
        let out = match cfg.connector {
            Connector::PixelShuffle { scale, .. } => {
                let sh = gpu.zeros(&[n / (scale * scale), d * scale * scale])?;
                b.list.push(embed::pixel_shuffle(gpu, &y, scale, &sh)?);
                let out = b.lin(
                    &sh,
                    w.get("vision.connector.weight"),
                    None,
                    Epilogue::None,
                    out_dim,
                )?;
                keep.push(sh);
                out
            }
            Connector::Linear { .. } => b.lin(
                &y,
                w.get("vision.connector.weight"),
                Some(w.get("vision.connector.bias")),
                Epilogue::None,
                out_dim,
            )?,
        };
        keep.push(y);
        Ok(VisionEncoder {
            cfg: cfg.clone(),
            image,
            out,
            dispatches: b.list,
            _keep: keep,
        })
    }

    /// `[tokens, out_dim]`, unscaled (the prefix applies [`Connector::output_scale`]).
    pub fn output(&self) -> &Tensor {
        &self.out
    }

    pub fn dispatches(&self) -> usize {
        self.dispatches.iter().map(Dispatch::count).sum()
    }

    /// Runs the tower on one model-ready image, then `after` (e.g. the prefix's image gather)
    /// in the same submission.
    pub fn run_with(&self, gpu: &Gpu, image: &[f32], after: &[&Dispatch]) -> Result<()> {
        check_image(&self.cfg, image)?;
        gpu.write(&self.image, image)?;
        let mut list: Vec<&Dispatch> = self.dispatches.iter().collect();
        list.extend_from_slice(after);
        gpu.run(&list)
    }

    /// Encodes one model-ready image (`[3, S, S]`, finite) and reads the tokens back.
    pub fn encode(&self, gpu: &Gpu, image: &[f32]) -> Result<Vec<f32>> {
        check_image(&self.cfg, image)?;
        gpu.write(&self.image, image)?;
        let list: Vec<&Dispatch> = self.dispatches.iter().collect();
        gpu.run(&list)?;
        gpu.read(&self.out)
    }
}
