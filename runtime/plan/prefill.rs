//! The prefill phase: per prefix layout, the recorded prefix embedding, each camera's image-token
//! gather and the VLM layers; per observation, the host writes the prompt rows and the state and
//! replays them, leaving every expert layer's prefix K/V on the device.

use super::recorder::Recorder;
use super::upload::GpuModel;
use super::vision::VisionEncoder;
use crate::error::Result;
use crate::gpu::{Dispatch, Gpu, Tensor};
use crate::model::forward::{self, PrefixInputs, PrefixKv};
use crate::model::PrefixLayout;
use std::time::Duration;
use web_time::Instant;

/// The prefill for one prefix layout.
pub(crate) struct Prefill {
    pub layout: PrefixLayout,
    /// The prompt's token-embedding rows, written per observation from the host's table (π0.5's
    /// table is 1 GB, more than one storage binding on many adapters, so it stays on the host).
    prompt_rows: Tensor,
    state_rows: Option<Tensor>,
    /// LingBot: the state, `[1, max_state_dim]`, and its suffix token's expert row.
    suffix_state: Option<Tensor>,
    pub state_row: Option<Tensor>,
    /// Text gather (+ the state row): writes every prefix row, zeros where images go.
    embed: Vec<Dispatch>,
    /// Per camera: its tower output added into its rows (run after the tower, per image).
    image_gathers: Vec<Dispatch>,
    /// The VLM layers.
    layers: Vec<Dispatch>,
    pub kv: Vec<PrefixKv<Tensor>>,
    /// Kept alive with the dispatches that bind them.
    _keep: Vec<Tensor>,
}

impl Prefill {
    pub fn build(
        gpu: &Gpu,
        model: &GpuModel,
        layout: PrefixLayout,
        vision: Option<&VisionEncoder>,
    ) -> Result<Prefill> {
        let cfg = &model.cfg;
        let (p, width) = (layout.len, cfg.vlm.width);
        let prompt_rows = gpu.zeros(&[layout.text_rows.max(1), width])?;
        let state_rows = cfg
            .state_token
            .then(|| gpu.zeros(&[p, cfg.max_state_dim]))
            .transpose()?;
        let suffix_state = cfg
            .suffix_state
            .then(|| gpu.zeros(&[1, cfg.max_state_dim]))
            .transpose()?;
        let inputs = PrefixInputs {
            prompt_rows: prompt_rows.clone(),
            state_rows: state_rows.clone(),
            suffix_state: suffix_state.clone(),
        };
        let mut r = Recorder::new(gpu);
        let mut h = forward::embed_prefix(&mut r, cfg, &model.weights, &layout, &inputs)?;
        let state_row = forward::suffix_state_row(&mut r, &model.weights, &inputs)?;
        let embed = r.take();
        let mut image_gathers = Vec::new();
        if let (Some(vc), Some(enc)) = (&cfg.vision, vision) {
            for c in 0..layout.cameras {
                forward::add_image_tokens(&mut r, vc, &layout, c, enc.output(), &mut h)?;
                image_gathers.extend(r.take());
            }
        }
        let (kv, _) = forward::vlm_layers(&mut r, cfg, &model.weights, h)?;
        let layers = r.take();
        Ok(Prefill {
            layout,
            prompt_rows,
            state_rows,
            suffix_state,
            state_row,
            embed,
            image_gathers,
            layers,
            kv,
            _keep: r.into_keep(),
        })
    }

    /// Every recorded dispatch in the order an observation runs them, the towers aside: the
    /// prefix embedding, each camera's image-token gather, the VLM layers.
    pub fn dispatches(&self) -> impl Iterator<Item = &Dispatch> {
        self.embed
            .iter()
            .chain(&self.image_gathers)
            .chain(&self.layers)
    }

    /// Runs the prefill for one observation: the prompt rows gathered from the host's token
    /// table, the state, each camera's tower, the VLM layers. Returns the time of the towers and
    /// of the VLM layers.
    pub fn run(
        &self,
        gpu: &Gpu,
        model: &GpuModel,
        vision: Option<&VisionEncoder>,
        images: &[Vec<f32>],
        tokens: &[u32],
        state: &[f32],
    ) -> Result<(Duration, Duration)> {
        let cfg = &model.cfg;
        let table = &model.host.embed_tokens.data;
        let width = cfg.vlm.width;
        let mut rows = Vec::with_capacity(tokens.len() * width);
        for &t in tokens {
            // Ids were checked against the vocabulary with the rest of the observation.
            rows.extend_from_slice(&table[t as usize * width..(t as usize + 1) * width]);
        }
        gpu.write_buffer(&self.prompt_rows.buffer, 0, bytemuck::cast_slice(&rows));
        if let Some(sr) = &self.state_rows {
            let p = self.layout.len;
            let mut rows = vec![0.0; p * cfg.max_state_dim];
            rows[(p - 1) * cfg.max_state_dim..].copy_from_slice(state);
            gpu.write(sr, &rows)?;
        }
        if let Some(ss) = &self.suffix_state {
            gpu.write(ss, state)?;
        }
        let t0 = Instant::now();
        let embed: Vec<&Dispatch> = self.embed.iter().collect();
        gpu.run(&embed)?;
        if let Some(enc) = vision {
            for (img, add) in images.iter().zip(&self.image_gathers) {
                enc.run_with(gpu, img, &[add])?;
            }
        }
        let t1 = Instant::now();
        let layers: Vec<&Dispatch> = self.layers.iter().collect();
        gpu.run(&layers)?;
        Ok((t1 - t0, t1.elapsed()))
    }
}
