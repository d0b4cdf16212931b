//! Weight upload: the typed weights resolved straight onto the device, one tensor at a time,
//! matrices in their stored precision (bf16 stays bf16), vectors in f32.

use crate::config::PolicyConfig;
use crate::error::Result;
use crate::gpu::{DType, Gpu, Tensor};
use crate::weights::schema::{resolve, HostSide, PolicyWeights, Store};
use crate::weights::WeightSource;

/// A policy's weights on one device, shared (`Arc`) by every decoder built on it.
pub struct GpuModel {
    /// The config the weights were resolved for.
    pub cfg: PolicyConfig,
    /// The weights the plan binds.
    pub weights: PolicyWeights<Tensor>,
    /// What only the host reads (token table, time conditioning).
    pub host: HostSide,
    bytes: u64,
}

struct GpuStore<'g> {
    gpu: &'g Gpu,
    bytes: u64,
}

impl Store for GpuStore<'_> {
    type W = Tensor;
    fn matrix(&mut self, shape: [usize; 2], stored: DType, data: Vec<f32>) -> Result<Tensor> {
        // f16 needs SHADER_F16; without it f32 holds the same values exactly.
        let dt = match stored {
            DType::F16 if !self.gpu.caps().f16 => DType::F32,
            d => d,
        };
        let t = self.gpu.upload_weight(&data, &shape, dt)?;
        self.bytes += t.bytes();
        Ok(t)
    }
    fn vector(&mut self, data: Vec<f32>) -> Result<Tensor> {
        let t = self.gpu.upload(&data, &[data.len()])?;
        self.bytes += t.bytes();
        Ok(t)
    }
}

impl GpuModel {
    /// Resolves `cfg`'s weights from `src` onto `gpu`.
    pub fn upload(gpu: &Gpu, cfg: &PolicyConfig, src: &dyn WeightSource) -> Result<GpuModel> {
        GpuModel::upload_with_progress(gpu, cfg, src, &mut |_| {})
    }

    /// [`GpuModel::upload`], reporting each tensor's name as it is read.
    pub fn upload_with_progress(
        gpu: &Gpu,
        cfg: &PolicyConfig,
        src: &dyn WeightSource,
        progress: &mut dyn FnMut(&str),
    ) -> Result<GpuModel> {
        cfg.validate()?;
        let mut store = GpuStore { gpu, bytes: 0 };
        let (weights, host) = resolve(cfg, src, &mut store, progress)?;
        Ok(GpuModel {
            cfg: cfg.clone(),
            weights,
            host,
            bytes: store.bytes,
        })
    }

    /// Bytes of weights on the device.
    pub fn bytes(&self) -> u64 {
        self.bytes
    }
}
