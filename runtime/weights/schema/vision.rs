//! The vision towers' typed weights, and their resolution from the schema's `vision.*` tensors
//! ([`crate::config::vision::VisionConfig::schema`]).

use super::{Affine, Resolver, Store};
use crate::config::vision::{Connector, Tower, VisionConfig};
use crate::error::Result;
use crate::gpu::DType;

/// One SigLIP block.
#[derive(Clone, Debug)]
pub struct SiglipLayer<W> {
    /// LayerNorm before attention.
    pub norm1: Affine<W>,
    /// Packed Q|K|V projection and bias.
    pub qkv: Affine<W>,
    /// Attention output projection.
    pub out: Affine<W>,
    /// LayerNorm before the MLP.
    pub norm2: Affine<W>,
    /// MLP in (GELU-tanh).
    pub fc1: Affine<W>,
    /// MLP out.
    pub fc2: Affine<W>,
}

/// The SigLIP tower and its connector.
#[derive(Clone, Debug)]
pub struct SiglipWeights<W> {
    /// Learned absolute position embedding `[patches, D]`.
    pub position: W,
    /// The patch convolution as an im2col GEMM matrix `[D, 3·p·p]`, and its bias.
    pub patch: Affine<W>,
    /// The blocks.
    pub layers: Vec<SiglipLayer<W>>,
    /// The post-LayerNorm.
    pub post_norm: Affine<W>,
    /// The connector's projection.
    pub connector: W,
    /// Its bias (π0.5's linear projector; SmolVLA's has none).
    pub connector_bias: Option<W>,
}

/// One Qwen2.5-VL block.
#[derive(Clone, Debug)]
pub struct QwenLayer<W> {
    /// RMSNorm gain before attention.
    pub norm1: W,
    /// Packed Q|K|V projection and bias.
    pub qkv: Affine<W>,
    /// Attention output projection.
    pub proj: Affine<W>,
    /// RMSNorm gain before the MLP.
    pub norm2: W,
    /// Packed gate|up projection and bias (SwiGLU).
    pub gate_up: Affine<W>,
    /// MLP out.
    pub down: Affine<W>,
}

/// Qwen2.5-VL's tower and patch merger.
#[derive(Clone, Debug)]
pub struct QwenWeights<W> {
    /// The Conv3d's temporal taps summed (a still image repeats its frame): `[D, 3·p·p]`,
    /// im2col's column order, f32 whatever the checkpoint's precision. No bias.
    pub patch: W,
    /// The blocks.
    pub layers: Vec<QwenLayer<W>>,
    /// The merger's RMSNorm gain (`ln_q`).
    pub merger_norm: W,
    /// `[merge²·D, merge²·D]`, exact GELU after it.
    pub merger_in: Affine<W>,
    /// `[out_dim, merge²·D]`.
    pub merger_out: Affine<W>,
}

/// A tower's weights, by tower kind.
#[derive(Clone, Debug)]
pub enum VisionWeights<W> {
    /// SmolVLA's and π0.5's.
    Siglip(SiglipWeights<W>),
    /// LingBot-VLA's.
    Qwen(QwenWeights<W>),
}

/// `[D, 3, T, p, p]` → `[D, 3, p, p]`: the sum over the temporal taps `T`.
fn fold_temporal(conv: &[f32], d: usize, temporal: usize, pp: usize) -> Vec<f32> {
    let mut out = vec![0f32; d * 3 * pp];
    for (o, chunk) in out
        .chunks_exact_mut(pp)
        .zip(conv.chunks_exact(temporal * pp))
    {
        for tap in chunk.chunks_exact(pp) {
            for (a, b) in o.iter_mut().zip(tap) {
                *a += b;
            }
        }
    }
    out
}

impl<S: Store> Resolver<'_, S> {
    pub(super) fn vision(&mut self, v: &VisionConfig) -> Result<VisionWeights<S::W>> {
        Ok(match v.tower {
            Tower::Siglip => VisionWeights::Siglip(self.siglip(v)?),
            Tower::Qwen2_5 {
                temporal_patch_size,
                ..
            } => VisionWeights::Qwen(self.qwen(v, temporal_patch_size)?),
        })
    }

    fn siglip(&mut self, v: &VisionConfig) -> Result<SiglipWeights<S::W>> {
        let (d, i, p) = (v.hidden_size, v.intermediate_size, v.patch_size);
        let stored = self.src.stored("vision.patch_embedding.weight")?;
        // The convolution [D, 3, p, p] read as [D, 3·p·p]: im2col's column order.
        let conv = self.values("vision.patch_embedding.weight")?;
        let patch = Affine {
            weight: self.store.matrix([d, 3 * p * p], stored, conv)?,
            bias: self.vector("vision.patch_embedding.bias")?,
        };
        let position = self.matrix("vision.position_embedding.weight", d)?;
        let mut layers = Vec::with_capacity(v.num_hidden_layers);
        for l in 0..v.num_hidden_layers {
            let pre = format!("vision.layers.{l}");
            let ln = |r: &mut Self, n: &str| -> Result<Affine<S::W>> {
                Ok(Affine {
                    weight: r.vector(&format!("{pre}.{n}.weight"))?,
                    bias: r.vector(&format!("{pre}.{n}.bias"))?,
                })
            };
            let norm1 = ln(self, "layer_norm1")?;
            let qkv = Affine {
                weight: self.rows(&Resolver::<S>::qkv_names(&pre, "weight"), d)?,
                bias: self.vector_rows(&Resolver::<S>::qkv_names(&pre, "bias"))?,
            };
            let out = self.affine(&format!("{pre}.self_attn.out_proj"), d)?;
            let norm2 = ln(self, "layer_norm2")?;
            let fc1 = self.affine(&format!("{pre}.mlp.fc1"), d)?;
            let fc2 = self.affine(&format!("{pre}.mlp.fc2"), i)?;
            layers.push(SiglipLayer {
                norm1,
                qkv,
                out,
                norm2,
                fc1,
                fc2,
            });
        }
        let post_norm = Affine {
            weight: self.vector("vision.post_layernorm.weight")?,
            bias: self.vector("vision.post_layernorm.bias")?,
        };
        let (connector, connector_bias) = match v.connector {
            Connector::PixelShuffle { scale, .. } => (
                self.matrix("vision.connector.weight", d * scale * scale)?,
                None,
            ),
            Connector::Linear { .. } | Connector::PatchMerger { .. } => (
                self.matrix("vision.connector.weight", d)?,
                Some(self.vector("vision.connector.bias")?),
            ),
        };
        Ok(SiglipWeights {
            position,
            patch,
            layers,
            post_norm,
            connector,
            connector_bias,
        })
    }

    fn qwen(&mut self, v: &VisionConfig, temporal: usize) -> Result<QwenWeights<S::W>> {
        let (d, i, p) = (v.hidden_size, v.intermediate_size, v.patch_size);
        // Kept in f32: the sum of two bf16 taps is not a bf16 value, and rounding it would
        // change the product the checkpoint defines. The matrix is small (D × 3·p·p).
        let conv = fold_temporal(
            &self.values("vision.patch_embed.weight")?,
            d,
            temporal,
            p * p,
        );
        let patch = self.store.matrix([d, 3 * p * p], DType::F32, conv)?;
        let mut layers = Vec::with_capacity(v.num_hidden_layers);
        for l in 0..v.num_hidden_layers {
            let pre = format!("vision.layers.{l}");
            let gate_up = ["gate", "up"].map(|x| format!("{pre}.mlp.{x}_proj"));
            layers.push(QwenLayer {
                norm1: self.vector(&format!("{pre}.norm1.weight"))?,
                qkv: self.affine(&format!("{pre}.attn.qkv"), d)?,
                proj: self.affine(&format!("{pre}.attn.proj"), d)?,
                norm2: self.vector(&format!("{pre}.norm2.weight"))?,
                gate_up: Affine {
                    weight: self.rows(&gate_up.clone().map(|n| n + ".weight"), d)?,
                    bias: self.vector_rows(&gate_up.map(|n| n + ".bias"))?,
                },
                down: self.affine(&format!("{pre}.mlp.down_proj"), i)?,
            });
        }
        let merged = d * v.merge() * v.merge();
        Ok(QwenWeights {
            patch,
            layers,
            merger_norm: self.vector("vision.merger.ln_q.weight")?,
            merger_in: self.affine("vision.merger.mlp.0", merged)?,
            merger_out: self.affine("vision.merger.mlp.2", merged)?,
        })
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn temporal_taps_fold_by_summing() {
        // D = 1, 3 channels, T = 2, 1 × 1 patches: channel c's taps are (c, 10 + c).
        let conv = [0.0, 10.0, 1.0, 11.0, 2.0, 12.0];
        assert_eq!(super::fold_temporal(&conv, 1, 2, 1), vec![10.0, 12.0, 14.0]);
    }
}
