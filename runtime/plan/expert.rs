//! The expert pass: per prefix layout, the recorded expert over the action buffer and the flow
//! step, in both ping-pong directions and with either noise source. The tick runners
//! ([`super::ticks`]) submit it every tick.

use super::prefill::Prefill;
use super::recorder::Recorder;
use super::upload::GpuModel;
use super::Buffers;
use crate::error::Result;
use crate::gpu::{Dispatch, Gpu, Stage, Tensor};
use crate::kernels::flow::{self, FlowMode, FlowStep, Noise};
use crate::model::forward::{self, Conditioning};

/// The expert pass + flow step dispatches for one prefix length.
pub(crate) struct ExpertPass {
    /// Expert input for the buffer in x[0] / x[1].
    pub first: [Dispatch; 2],
    pub middle: Vec<Dispatch>,
    /// Flow step x[0]→x[1] / x[1]→x[0], with Philox or caller noise.
    pub flow_philox: [Dispatch; 2],
    pub flow_noise: [Dispatch; 2],
    _keep: Vec<Tensor>,
}

impl ExpertPass {
    pub fn build(gpu: &Gpu, model: &GpuModel, bufs: &Buffers, pf: &Prefill) -> Result<ExpertPass> {
        let cfg = &model.cfg;
        let w = &model.weights;
        let sch = &bufs.schedule;
        let t = sch.tokens;
        let mut r = Recorder::new(gpu);
        // One input projection per ping-pong buffer, both into the same h.
        let h = gpu.zeros(&[t, cfg.expert.width])?;
        for x in &bufs.x {
            forward::embed_suffix(&mut r, w, x, &mut h.clone())?;
        }
        let first: [Dispatch; 2] = r
            .take()
            .try_into()
            .unwrap_or_else(|_| unreachable!("one dispatch per buffer"));
        let cond = Conditioning {
            levels: &bufs.levels,
            norm_table: bufs.norm_table.as_ref(),
            site_stride: bufs.site_stride,
            action_time_bias: bufs.action_time_bias.as_ref(),
        };
        let shape =
            forward::expert_attention(cfg, pf.layout.len, t, sch.block_len, sch.suffix_keys);
        let state = pf.state_row.as_ref();
        let v = forward::expert(&mut r, cfg, w, &cond, &pf.kv, h.clone(), state, shape)?;
        let middle = r.take();
        let flow = |from: usize, mode: FlowMode<&Tensor>| -> Result<Dispatch> {
            let mut d = flow::flow_step(
                gpu,
                &FlowStep {
                    x_in: &bufs.x[from],
                    v: &v,
                    delta: &bufs.delta,
                    x_out: &bufs.x[1 - from],
                    popped: Some(&bufs.popped),
                    n_slots: sch.n_slots,
                    mode,
                    state: &bufs.state,
                    guide: bufs.guide.as_ref(),
                },
            )?;
            d.stage = Stage::part("flow");
            Ok(d)
        };
        let flow_philox = [
            flow(0, FlowMode::Shift(Noise::Philox))?,
            flow(1, FlowMode::Shift(Noise::Philox))?,
        ];
        let flow_noise = [
            flow(0, FlowMode::Shift(Noise::Buffer(&bufs.noise)))?,
            flow(1, FlowMode::Shift(Noise::Buffer(&bufs.noise)))?,
        ];
        let mut keep = r.into_keep();
        keep.extend([h, v]);
        Ok(ExpertPass {
            first,
            middle,
            flow_philox,
            flow_noise,
            _keep: keep,
        })
    }

    /// The tick's dispatch list for the buffer in x[`cur`], with caller noise or Philox.
    pub fn list(&self, cur: usize, caller_noise: bool) -> impl Iterator<Item = &Dispatch> {
        let flows = if caller_noise {
            &self.flow_noise
        } else {
            &self.flow_philox
        };
        std::iter::once(&self.first[cur])
            .chain(&self.middle)
            .chain(std::iter::once(&flows[cur]))
    }

    /// A wgpu command encoder holding the tick's pass.
    pub fn encoder(&self, gpu: &Gpu, cur: usize, caller_noise: bool) -> wgpu::CommandEncoder {
        let mut enc = gpu
            .device()
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("tick"),
            });
        {
            let mut cp = enc.begin_compute_pass(&wgpu::ComputePassDescriptor::default());
            for d in self.list(cur, caller_noise) {
                d.encode(&mut cp);
            }
        }
        enc
    }

    /// GPU dispatches one tick encodes (a linear's `pack_x` counts as one).
    pub fn dispatches(&self) -> usize {
        self.list(0, false).map(Dispatch::count).sum()
    }
}
