//! flashvla in the browser: the core built for `wasm32-unknown-unknown` on wgpu's WebGPU backend,
//! behind a small wasm-bindgen API the page (`web/index.html`) and the browser tests use.
//!
//! Nothing here may block: the device is requested with an awaited promise
//! ([`WebGpu::open`]) and each tick's chunk arrives through an awaited readback
//! ([`WebStreamer::step`], over `Streamer::step_async`). A tick is the same step plan the native
//! wgpu path encodes, in one submit. Adapters without `shader-f16` (SwiftShader, many browsers and
//! phones) get the f32 and bf16-in-u32 kernel variants the native CPU adapters use; the launchers
//! pick them from the features the device was granted.
//!
//! A policy loads from bytes the page fetched: a canonical `config.json`'s text and the
//! `model.safetensors` bytes ([`WebPolicy::load_on_gpu`]). Prompts come as token ids for now.

use flashvla::preprocess::synthetic::{synthetic_observation, ObsShape};
use flashvla::{Device, Gpu, GpuOptions, Observation, Policy, Step, StreamOptions, Streamer};
use std::sync::Arc;
use wasm_bindgen::prelude::*;

/// flashvla's error as a JavaScript `Error` with the same message.
fn js(e: flashvla::Error) -> JsError {
    JsError::new(&e.to_string())
}

/// An open WebGPU device (the browser's adapter).
#[wasm_bindgen]
pub struct WebGpu {
    gpu: Arc<Gpu>,
}

#[wasm_bindgen]
impl WebGpu {
    /// Requests the browser's adapter and a device with the features flashvla can use.
    pub async fn open() -> Result<WebGpu, JsError> {
        let gpu = Gpu::request(&GpuOptions::default()).await.map_err(js)?;
        Ok(WebGpu { gpu: Arc::new(gpu) })
    }

    /// The adapter, in one line. Browsers hide adapter names, so an unnamed one says what it is.
    pub fn describe(&self) -> String {
        let info = self.gpu.info();
        if info.name.is_empty() {
            format!(
                "WebGPU adapter ({:?}; a CPU one is SwiftShader in Chromium)",
                info.device_type
            )
        } else {
            self.gpu.describe()
        }
    }

    /// Whether the device was granted `shader-f16` (without it f16 weights load as f32).
    #[wasm_bindgen(getter, js_name = shaderF16)]
    pub fn shader_f16(&self) -> bool {
        self.gpu.caps().f16
    }

    /// Whether the device was granted subgroup operations.
    #[wasm_bindgen(getter)]
    pub fn subgroups(&self) -> bool {
        self.gpu.caps().subgroup
    }
}

/// A loaded policy.
#[wasm_bindgen]
pub struct WebPolicy {
    policy: Policy,
}

#[wasm_bindgen]
impl WebPolicy {
    /// Loads a canonical checkpoint (`config.json`'s text, `model.safetensors`' bytes) onto
    /// `gpu`. A bad checkpoint is an `Error` naming what is wrong (the file, the tensor).
    #[wasm_bindgen(js_name = loadOnGpu)]
    pub fn load_on_gpu(
        gpu: &WebGpu,
        config_json: &str,
        safetensors: Vec<u8>,
    ) -> Result<WebPolicy, JsError> {
        Self::load(Device::Gpu(Arc::clone(&gpu.gpu)), config_json, safetensors)
    }

    /// Loads it for the kernels' CPU twins (exact, slow, no GPU): the GPU stream's oracle.
    #[wasm_bindgen(js_name = loadOnCpu)]
    pub fn load_on_cpu(config_json: &str, safetensors: Vec<u8>) -> Result<WebPolicy, JsError> {
        Self::load(Device::CpuTwins, config_json, safetensors)
    }

    fn load(device: Device, config_json: &str, bytes: Vec<u8>) -> Result<WebPolicy, JsError> {
        let policy = Policy::from_bytes(config_json, bytes)
            .device(device)
            .load()
            .map_err(js)?;
        Ok(WebPolicy { policy })
    }

    /// A FlashVLA stream (cold start, then a chunk every tick) whose noise comes from `seed`.
    pub fn streamer(&self, seed: u32) -> Result<WebStreamer, JsError> {
        let stream = self
            .policy
            .streamer(StreamOptions { seed: seed.into() })
            .map_err(js)?;
        Ok(WebStreamer {
            shape: ObsShape::of_config(self.policy.config()),
            stream,
        })
    }

    /// `"gpu"` or `"cpu"`.
    #[wasm_bindgen(getter)]
    pub fn backend(&self) -> String {
        self.policy.backend().name().to_string()
    }

    /// Actions per row of a chunk.
    #[wasm_bindgen(getter, js_name = actionDim)]
    pub fn action_dim(&self) -> usize {
        self.policy.config().action_dim
    }

    /// Rows per chunk.
    #[wasm_bindgen(getter, js_name = chunkSize)]
    pub fn chunk_size(&self) -> usize {
        self.policy.config().stream.chunk_size
    }

    /// Chunks in flight (N): the cold start holds N − 1 ticks.
    #[wasm_bindgen(getter, js_name = numSlots)]
    pub fn num_slots(&self) -> usize {
        self.policy.config().stream.num_slots
    }
}

/// One episode's stream.
#[wasm_bindgen]
pub struct WebStreamer {
    stream: Streamer,
    shape: ObsShape,
}

#[wasm_bindgen]
impl WebStreamer {
    /// Observes prompt token ids and the raw state (and, for policies with cameras, the
    /// model-ready images of every camera concatenated, `[cameras, 3, S, S]` in [−1, 1]).
    pub fn observe(
        &mut self,
        tokens: Vec<u32>,
        state: Vec<f32>,
        images: Option<Vec<f32>>,
    ) -> Result<(), JsError> {
        let cameras = self.stream.policy().config().cameras.len().max(1);
        let images = match images {
            None => Vec::new(),
            Some(all) => {
                let per = all.len() / cameras;
                if per == 0 || all.len() % cameras != 0 {
                    return Err(JsError::new(&format!(
                        "{} image values do not split into {cameras} cameras",
                        all.len()
                    )));
                }
                all.chunks(per).map(<[f32]>::to_vec).collect()
            }
        };
        let obs = Observation {
            images,
            tokens,
            state,
        };
        self.stream.observe(&obs).map_err(js)
    }

    /// Observes tick `tick` of the synthetic stream `flashvla run` feeds (the same prompt, state
    /// and images), so the page's actions can be compared with the native run's.
    #[wasm_bindgen(js_name = observeSynthetic)]
    pub fn observe_synthetic(&mut self, tick: u32) -> Result<(), JsError> {
        let obs = synthetic_observation(&self.shape, tick as usize);
        self.stream.observe(&obs).map_err(js)
    }

    /// One tick: the expert pass over the whole buffer and a flow step, submitted once; resolves
    /// with the chunk (or the cold-start hold) once its readback arrives.
    pub async fn step(&mut self) -> Result<WebStep, JsError> {
        let dim = self.stream.policy().config().action_dim;
        let step = self.stream.step_async().await.map_err(js)?;
        let chunk = !step.is_hold();
        let actions = match step {
            Step::Hold(rows) | Step::Chunk(rows) => rows.concat(),
        };
        Ok(WebStep {
            chunk,
            actions,
            dim,
        })
    }

    /// Starts a new episode (the next ticks are the cold start).
    pub fn reset(&mut self) -> Result<(), JsError> {
        self.stream.reset().map_err(js)
    }
}

/// What one tick produced.
#[wasm_bindgen]
pub struct WebStep {
    chunk: bool,
    actions: Vec<f32>,
    dim: usize,
}

#[wasm_bindgen]
impl WebStep {
    /// An executable chunk (false: the cold-start hold).
    #[wasm_bindgen(getter, js_name = isChunk)]
    pub fn is_chunk(&self) -> bool {
        self.chunk
    }

    /// Un-normalised actions, `[chunk_size · action_dim]`, row-major.
    #[wasm_bindgen(getter)]
    pub fn actions(&self) -> Vec<f32> {
        self.actions.clone()
    }

    /// Actions per row.
    #[wasm_bindgen(getter, js_name = actionDim)]
    pub fn action_dim(&self) -> usize {
        self.dim
    }
}
