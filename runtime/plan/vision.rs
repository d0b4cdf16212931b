//! The vision tower on the GPU: [`crate::model::forward::vision_tower`] recorded once, replayed
//! per image.

use super::recorder::Recorder;
use crate::config::vision::{check_image, VisionConfig};
use crate::error::Result;
use crate::gpu::{Dispatch, Gpu, Tensor};
use crate::model::forward;
use crate::weights::schema::VisionWeights;

/// A recorded vision tower: write an image, replay, read (or hand `output` to the prefill).
pub struct VisionEncoder {
    cfg: VisionConfig,
    image: Tensor,
    out: Tensor,
    dispatches: Vec<Dispatch>,
    _keep: Vec<Tensor>,
}

impl VisionEncoder {
    /// Records the tower for `cfg` with weights `w`.
    pub fn new(gpu: &Gpu, cfg: &VisionConfig, w: &VisionWeights<Tensor>) -> Result<VisionEncoder> {
        cfg.validate()?;
        let s = cfg.image_size;
        let image = gpu.zeros(&[3, s, s])?;
        let mut r = Recorder::new(gpu);
        let out = forward::vision_tower(&mut r, cfg, w, &image)?;
        let dispatches = r.take();
        Ok(VisionEncoder {
            cfg: cfg.clone(),
            image,
            out,
            dispatches,
            _keep: r.into_keep(),
        })
    }

    /// `[tokens, out_dim]`, unscaled (the prefix applies the connector's output scale).
    pub fn output(&self) -> &Tensor {
        &self.out
    }

    /// GPU dispatches per image.
    pub fn dispatches(&self) -> usize {
        self.dispatches.iter().map(Dispatch::count).sum()
    }

    /// The recorded dispatches, in order.
    pub(crate) fn list(&self) -> &[Dispatch] {
        &self.dispatches
    }

    /// Checks one model-ready image and writes it into the tower's input.
    pub(crate) fn write_image(&self, gpu: &Gpu, image: &[f32]) -> Result<()> {
        check_image(&self.cfg, image)?;
        gpu.write(&self.image, image)
    }

    /// Runs the tower on one model-ready image, then `after` (e.g. the prefix's image gather)
    /// in the same submission.
    pub fn run_with(&self, gpu: &Gpu, image: &[f32], after: &[&Dispatch]) -> Result<()> {
        self.write_image(gpu, image)?;
        let mut list: Vec<&Dispatch> = self.dispatches.iter().collect();
        list.extend_from_slice(after);
        gpu.run(&list)
    }

    /// Encodes one model-ready image (`[3, S, S]`, finite) and reads the tokens back.
    pub fn encode(&self, gpu: &Gpu, image: &[f32]) -> Result<Vec<f32>> {
        self.run_with(gpu, image, &[])?;
        gpu.read(&self.out)
    }
}
