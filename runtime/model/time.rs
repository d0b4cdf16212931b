//! The time conditioning, folded into per-noise-level tables at load: FlashVLA runs a fixed grid
//! of levels, so the time MLP and every norm's dense layer leave the hot path.

use super::ops::HostTensor;
use crate::config::PolicyConfig;
use crate::kernels::embed;
use crate::kernels::linear::{linear_ref, Epilogue};
use crate::weights::schema::{Affine, HostSide};

/// Everything the time conditioning contributes, per noise level.
#[derive(Clone, Debug)]
pub struct TimeTables {
    /// The noise level t of each level index.
    pub t: Vec<f32>,
    /// `[levels, sites · k · width]`: per norm site, `k` blocks of `width` (scale, shift[, gate]);
    /// empty without adaRMS/FiLM.
    pub norm: Vec<f32>,
    /// Values per site (`k · width`): 3·width for adaRMS, 2·width for FiLM, 0 otherwise.
    pub site_stride: usize,
    /// SmolVLA: `[levels, width]` = time half of action_time_mlp_in · emb(t) + its bias.
    pub action_time_bias: Vec<f32>,
}

impl TimeTables {
    /// The tables at noise levels `t`, on the CPU twins.
    pub fn new(cfg: &PolicyConfig, host: &HostSide, t: &[f32]) -> TimeTables {
        let width = cfg.expert.width;
        let n = t.len();
        let emb = embed::time_embedding_ref(t, width, cfg.min_period, cfg.max_period);
        let lin = |x: &[f32], a: &Affine<HostTensor>, epi: Epilogue| -> Vec<f32> {
            let rows = a.weight.shape[0];
            let mut out = vec![0.0; n * rows];
            let k = x.len() / n;
            linear_ref(
                x,
                &a.weight.data,
                Some(&a.bias.data),
                n,
                k,
                epi,
                None,
                None,
                &mut out,
            );
            out
        };
        let k = cfg.time_conditioning.norm_modulations().unwrap_or(0);
        let mut norm = Vec::new();
        if k > 0 {
            // cond = SiLU(time_mlp_out(SiLU(time_mlp_in(emb(t))))) (note the trailing SiLU), or
            // the embedding itself where there is no time MLP (LingBot-VLA).
            let cond = match &host.time_mlp {
                Some((mlp_in, mlp_out)) => {
                    let h = lin(&emb, mlp_in, Epilogue::Silu);
                    lin(&h, mlp_out, Epilogue::Silu)
                }
                None => emb.clone(),
            };
            let per_site: Vec<Vec<f32>> = host
                .norm_dense
                .iter()
                .map(|d| lin(&cond, d, Epilogue::None))
                .collect();
            for l in 0..n {
                for site in &per_site {
                    norm.extend_from_slice(&site[l * k * width..(l + 1) * k * width]);
                }
            }
        }
        let action_time_bias = match &host.action_time_in {
            Some(a) => lin(&emb, a, Epilogue::None),
            None => Vec::new(),
        };
        TimeTables {
            t: t.to_vec(),
            norm,
            site_stride: k * width,
            action_time_bias,
        }
    }
}
