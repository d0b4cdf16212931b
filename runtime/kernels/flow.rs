//! The flow-matching step of the streaming action decoder, and a counter-based Gaussian RNG
//! (`shaders/flow.wgsl`).
//!
//! The action buffer is `[N·C, A]`: N slots of C actions × A dims, slot 0 cleanest. One step computes
//! `y_i = x_in[i] − delta[i]·v[i]` per slot, then places the slots according to the tick's
//! [`StepMode`], a *runtime* field of the [`FlowState`] uniform:
//!
//! - [`StepMode::Euler`]: `x_out[i] = y_i` — isolated baseline steps, no noise.
//! - [`StepMode::Shift`] (steady tick): `x_out[i] = y_{i+1}`, fresh noise enters slot N−1.
//! - [`StepMode::Cold`] (FlashVLA cold start): `x_out[i] = y_i` for `i < n_valid`, fresh noise
//!   enters slot `n_valid` (if `< N`), later slots are 0; nothing moves. Cold tick `k` runs with
//!   `n_valid = k + 1`, so after it slot `k + 1` holds fresh noise for the next tick.
//!
//! With the state's `pop` flag set (and a `popped` tensor bound), slot 0's `y` is also written to a
//! `[C, A]` tensor; with it clear, `popped` is left untouched. So one prebuilt dispatch (or a
//! ping-pong pair) runs a whole cold start and then the steady state: between ticks the caller
//! only rewrites the state with [`FlowStateBuffer::write`].
//!
//! **Padding.** Slots `i ≥ n_valid` are padding: their `y` is 0. So Euler writes them as 0, and a
//! shift moves that zero padding left with everything else (output slots `n_valid−1 .. N−2` are 0)
//! while slot N−1 still receives fresh noise, i.e. the valid region ends one slot earlier and the
//! noise slot is always the last one. `n_valid ≥ N` means no padding (and, in COLD, no fresh slot).
//!
//! **Build-time choices.** A dispatch is built for one fresh-noise source ([`FlowMode`]: Philox,
//! a caller buffer, or none), for whether a `popped` tensor is bound and for whether an RTC
//! `guide` is bound; everything else is the state's.
//!
//! **RTC guidance.** With a `guide` bound (`[2, N·C, A]`: the target, then the weights) and a
//! state whose `guidance` g is non-zero ([`FlowState::guided`]), each velocity is first guided,
//! `v′ = v − g·(target − (x − t·v))·weight` at the state's `guide_time` t, and `y` uses `v′`
//! (see [`crate::model::rtc`]). g = 0 is the plain step.
//!
//! **RNG.** Element `e` of a noise run (the fresh slot — slot N−1 in SHIFT, slot `n_valid` in
//! COLD — or a [`gaussian`] tensor) comes from Philox4x32-10 with counter `(e / 4, tick, 0, 0)` and
//! key `(seed as u32, (seed >> 32) as u32)`, output word `e % 4`; words (0, 1) and (2, 3) each make
//! one Box–Muller pair. The fresh slot at tick `t` therefore equals the first C·A values of
//! `gaussian(seed, t)`: fill an initial buffer with a tick that no step uses (e.g. steps count from
//! 1 and the fill uses tick 0), or the two repeat.

use super::{expect_f32, expect_u32};
use crate::error::{Error, Result};
use crate::gpu::{build, grid, Access, Bind, Dispatch, Gpu, ShaderFamily, ShaderSpec, Tensor};
use std::sync::Arc;

const KERNEL: &str = "flow";
const LAYOUT: &[Access] = &[
    Access::Uniform,   // static params
    Access::Uniform,   // FlowState
    Access::ReadWrite, // x_out
    Access::ReadWrite, // popped
    Access::Read,      // x_in
    Access::Read,      // v
    Access::Read,      // delta
    Access::Read,      // noise
    Access::Read,      // guide (RTC)
];
/// `gaussian` and `bits` bind a prefix of the step's layout: params, state, out.
const RNG_LAYOUT: &[Access] = &[Access::Uniform, Access::Uniform, Access::ReadWrite];
const WORKGROUP: u64 = 64;

/// Where the fresh slot's noise comes from. `T` is `&Tensor` for launches, `&[f32]` for the twin.
#[derive(Clone, Copy, Debug)]
pub enum Noise<T> {
    /// Philox4x32-10 + Box–Muller keyed by the [`FlowState`]'s seed and tick.
    Philox,
    /// Copied from a caller's `[C, A]` buffer.
    Buffer(T),
}

/// What a step dispatch is built with: its fresh-noise source. The step it *takes* each tick
/// (Euler, shift or cold start) is the state's [`StepMode`], so every variant runs every mode.
#[derive(Clone, Copy, Debug)]
pub enum FlowMode<T> {
    /// No noise source: meant for dispatches that only run [`StepMode::Euler`] ticks. A SHIFT or
    /// COLD tick on such a dispatch writes its fresh slot as 0.
    Euler,
    /// Fresh noise (SHIFT and COLD ticks) from this source. The streaming plan's dispatch.
    Shift(Noise<T>),
}

impl<T> FlowMode<T> {
    /// The fresh-noise source, if any.
    pub fn noise(self) -> Option<Noise<T>> {
        match self {
            FlowMode::Euler => None,
            FlowMode::Shift(n) => Some(n),
        }
    }
}

/// The step a tick takes: [`FlowState::mode`] holds it as a `u32`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u32)]
pub enum StepMode {
    /// `x_out[i] = y_i`; no noise.
    Euler = 0,
    /// `x_out[i] = y_{i+1}`, `x_out[N−1] = noise`.
    Shift = 1,
    /// `x_out[i] = y_i` for `i < n_valid`, `x_out[n_valid] = noise`, 0 after.
    Cold = 2,
}

impl StepMode {
    fn from_u32(m: u32) -> Option<Self> {
        Some(match m {
            0 => StepMode::Euler,
            1 => StepMode::Shift,
            2 => StepMode::Cold,
            _ => return None,
        })
    }
}

crate::shader_params! {
/// The per-tick values, laid out as the shader's `State` uniform (32 bytes).
pub struct FlowState {
    /// The Philox key: the seed's low and high words.
    pub key: [u32; 2],
    /// Philox counter word 1.
    pub tick: u32,
    /// Slots at or past this index are padding (0); in COLD, the slot that gets fresh noise.
    /// Ignored by [`gaussian`].
    pub n_valid: u32,
    /// A [`StepMode`] as `u32`. Ignored by [`gaussian`].
    pub mode: u32,
    /// 1: write `popped = y_0` (when the dispatch has a `popped` tensor); 0: leave it untouched.
    pub pop: u32,
    /// RTC: LeRobot's time t of this step (the clean-chunk estimate is `x − t·v`).
    pub guide_time: f32,
    /// RTC: the guidance weight g(t); 0 (the default) takes the plain step. Needs a dispatch
    /// with a guide bound.
    pub guidance: f32,
}
}

impl FlowState {
    /// The steady streaming tick: [`FlowState::steady`] (SHIFT, pop on).
    pub fn new(seed: u64, tick: u32, n_valid: u32) -> Self {
        Self::steady(seed, tick, n_valid)
    }
    /// A state for any mode and pop flag.
    pub fn with(seed: u64, tick: u32, n_valid: u32, mode: StepMode, pop: bool) -> Self {
        FlowState {
            key: [seed as u32, (seed >> 32) as u32],
            tick,
            n_valid,
            mode: mode as u32,
            pop: pop as u32,
            guide_time: 0.0,
            guidance: 0.0,
        }
    }
    /// Steady tick: SHIFT with pop. `n_valid` is normally N (the buffer is full).
    pub fn steady(seed: u64, tick: u32, n_valid: u32) -> Self {
        Self::with(seed, tick, n_valid, StepMode::Shift, true)
    }
    /// Cold-start tick: COLD, no pop. Cold tick `k` (from 0) has `n_valid = k + 1`.
    pub fn cold(seed: u64, tick: u32, n_valid: u32) -> Self {
        Self::with(seed, tick, n_valid, StepMode::Cold, false)
    }
    /// Isolated Euler step: EULER, no pop.
    pub fn euler(seed: u64, tick: u32, n_valid: u32) -> Self {
        Self::with(seed, tick, n_valid, StepMode::Euler, false)
    }
    /// This state with RTC guidance at time `time` and weight `guidance` (0: none).
    pub fn guided(mut self, time: f32, guidance: f32) -> Self {
        self.guide_time = time;
        self.guidance = guidance;
        self
    }
    /// This state with the pop flag set or cleared.
    pub fn with_pop(mut self, pop: bool) -> Self {
        self.pop = pop as u32;
        self
    }
    pub fn seed(&self) -> u64 {
        self.key[0] as u64 | (self.key[1] as u64) << 32
    }
    /// The decoded mode; an error for a `mode` that is not a [`StepMode`].
    pub fn step_mode(&self) -> Result<StepMode> {
        StepMode::from_u32(self.mode).ok_or_else(|| {
            Error::launch(
                KERNEL,
                format!(
                    "state mode {} is not a step mode (0 euler, 1 shift, 2 cold)",
                    self.mode
                ),
            )
        })
    }
    /// Whether this tick pops slot 0.
    pub fn pops(&self) -> bool {
        self.pop != 0
    }
    /// Refuses a `mode` outside [`StepMode`], a `pop` other than 0/1 or non-finite guidance.
    pub fn check(&self) -> Result<()> {
        self.step_mode()?;
        if !(self.guide_time.is_finite() && self.guidance.is_finite()) {
            return Err(Error::launch(
                KERNEL,
                format!(
                    "state guidance {} at time {} must be finite",
                    self.guidance, self.guide_time
                ),
            ));
        }
        if self.pop > 1 {
            return Err(Error::launch(
                KERNEL,
                format!("state pop flag {} must be 0 or 1", self.pop),
            ));
        }
        Ok(())
    }
}

/// A [`FlowState`] on the device, bound by reference: writing it changes what every dispatch
/// built on it does next, without rebuilding them.
pub struct FlowStateBuffer {
    pub buffer: wgpu::Buffer,
}

impl FlowStateBuffer {
    /// Uploads `state`.
    ///
    /// # Panics
    /// If `state` fails [`FlowState::check`]; [`FlowStateBuffer::try_new`] returns the error.
    pub fn new(gpu: &Gpu, state: &FlowState) -> Self {
        Self::try_new(gpu, state).unwrap_or_else(|e| panic!("{e}"))
    }
    /// Uploads `state`, or refuses one that fails [`FlowState::check`].
    pub fn try_new(gpu: &Gpu, state: &FlowState) -> Result<Self> {
        state.check()?;
        Ok(FlowStateBuffer {
            buffer: gpu.uniform(state),
        })
    }
    /// Queues the update; it lands before the next submission. A state that fails
    /// [`FlowState::check`] is refused and the buffer keeps its previous value.
    pub fn write(&self, gpu: &Gpu, state: &FlowState) -> Result<()> {
        state.check()?;
        gpu.write_buffer(&self.buffer, 0, bytemuck::bytes_of(state));
        Ok(())
    }
}

/// Arguments of one flow step dispatch. `x_in`, `v` and `x_out` are `[N·C, A]`, `delta` is `[N]`,
/// `popped` and a noise buffer are `[C, A]`, an RTC `guide` is `[2, N·C, A]`. `x_out` must not be `x_in`: slots move, so the caller
/// ping-pongs. `mode` picks the fresh-noise source; the step itself follows `state` at run time.
pub struct FlowStep<'a> {
    pub x_in: &'a Tensor,
    pub v: &'a Tensor,
    pub delta: &'a Tensor,
    pub x_out: &'a Tensor,
    pub popped: Option<&'a Tensor>,
    pub n_slots: usize,
    pub mode: FlowMode<&'a Tensor>,
    pub state: &'a FlowStateBuffer,
    pub guide: Option<&'a Tensor>,
}

crate::shader_params! {
struct Params {
    n_slots: u32,
    slot_len: u32,
    blocks: u32,
    _pad: u32,
}
}

impl Params {
    fn new(n_slots: usize, slot_len: usize) -> Self {
        Params {
            n_slots: n_slots as u32,
            slot_len: slot_len as u32,
            blocks: slot_len.div_ceil(4) as u32,
            _pad: 0,
        }
    }
    fn workgroups(&self) -> u64 {
        (self.n_slots as u64 * self.blocks as u64).div_ceil(WORKGROUP)
    }
}

/// `noise`: 0 none, 1 Philox, 2 buffer (the shader's `NOISE`); `pop`: a popped tensor is bound;
/// `guide`: an RTC guide is bound.
fn step_spec(noise: NoiseCode, pop: bool, guide: bool) -> ShaderSpec {
    ShaderSpec {
        consts: shader_consts(),
        constants: vec![
            ("NOISE", noise as u32 as f64),
            ("POP", pop as u32 as f64),
            ("GUIDE", guide as u32 as f64),
        ],
        ..ShaderSpec::new(ShaderFamily::Flow, "update", LAYOUT)
    }
}

/// A step dispatch's fresh-noise source, as the shader's `NOISE` override.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
enum NoiseCode {
    None = 0,
    Philox = 1,
    Buffer = 2,
}

/// The step modes and noise codes, as the WGSL consts the shader compares against.
fn shader_consts() -> Vec<(&'static str, u32)> {
    vec![
        ("MODE_EULER", StepMode::Euler as u32),
        ("MODE_SHIFT", StepMode::Shift as u32),
        ("MODE_COLD", StepMode::Cold as u32),
        ("NOISE_NONE", NoiseCode::None as u32),
        ("NOISE_PHILOX", NoiseCode::Philox as u32),
        ("NOISE_BUFFER", NoiseCode::Buffer as u32),
    ]
}

#[cfg(test)]
pub(crate) fn param_checks() -> Vec<super::ParamCheck> {
    use super::ParamCheck;
    let step = step_spec(NoiseCode::Philox, true, false);
    vec![
        ParamCheck::of::<Params>(step.clone(), 0),
        ParamCheck::of::<FlowState>(step, 1),
    ]
}

fn rng_spec(bits: bool) -> ShaderSpec {
    let entry = if bits { "bits" } else { "gaussian" };
    ShaderSpec {
        defines: if bits {
            vec![("BITS", "1".into())]
        } else {
            vec![]
        },
        consts: shader_consts(),
        ..ShaderSpec::new(ShaderFamily::Flow, entry, RNG_LAYOUT)
    }
}

/// All WGSL variants this family can request (for naga validation). The step's build choices are
/// `override` constants and its mode is runtime state, so one source covers all of them.
pub fn variants() -> Vec<ShaderSpec> {
    vec![
        step_spec(NoiseCode::Philox, false, false),
        step_spec(NoiseCode::None, true, true),
        rng_spec(false),
        rng_spec(true),
    ]
}

fn same(a: &Tensor, b: &Tensor) -> bool {
    Arc::ptr_eq(&a.buffer, &b.buffer)
}

/// Validates `a` and builds the dispatch.
pub fn flow_step(gpu: &Gpu, a: &FlowStep) -> Result<Dispatch> {
    let x = a.x_in;
    if x.shape.len() != 2 {
        return Err(Error::launch(
            KERNEL,
            format!("x_in must be [N*C, A], got {:?}", x.shape),
        ));
    }
    let (rows, dims) = (x.shape[0], x.shape[1]);
    let n = a.n_slots;
    if n == 0 || rows == 0 || dims == 0 || rows % n != 0 {
        return Err(Error::launch(
            KERNEL,
            format!("x_in {:?} is not N={n} non-empty slots of [C, A]", x.shape),
        ));
    }
    let chunk = rows / n;
    expect_f32(KERNEL, "x_in", x, &[rows, dims])?;
    expect_f32(KERNEL, "v", a.v, &[rows, dims])?;
    expect_f32(KERNEL, "x_out", a.x_out, &[rows, dims])?;
    expect_f32(KERNEL, "delta", a.delta, &[n])?;
    if let Some(p) = a.popped {
        expect_f32(KERNEL, "popped", p, &[chunk, dims])?;
    }
    let source = a.mode.noise();
    let noise = match source {
        Some(Noise::Buffer(t)) => {
            expect_f32(KERNEL, "noise", t, &[chunk, dims])?;
            Some(t)
        }
        _ => None,
    };
    // Outputs must not alias inputs or each other: slots move across invocations, and wgpu
    // refuses a buffer bound both read-only and read-write in one dispatch anyway.
    if let Some(g) = a.guide {
        expect_f32(KERNEL, "guide", g, &[2, rows, dims])?;
    }
    let mut reads = vec![("x_in", x), ("v", a.v), ("delta", a.delta)];
    reads.extend(noise.map(|t| ("noise", t)));
    reads.extend(a.guide.map(|t| ("guide", t)));
    let mut writes = vec![("x_out", a.x_out)];
    writes.extend(a.popped.map(|t| ("popped", t)));
    for (i, &(w, o)) in writes.iter().enumerate() {
        for &(r, t) in reads.iter().chain(&writes[..i]) {
            if same(o, t) {
                return Err(Error::launch(
                    KERNEL,
                    format!(
                        "{w} {:?} must be a different buffer from {r} (ping-pong two buffers)",
                        o.shape
                    ),
                ));
            }
        }
    }
    let (noise_id, noise_name) = match source {
        None => (NoiseCode::None, "no noise"),
        Some(Noise::Philox) => (NoiseCode::Philox, "philox"),
        Some(Noise::Buffer(_)) => (NoiseCode::Buffer, "noise buffer"),
    };
    let pop = a.popped.is_some();
    let guided = a.guide.is_some();
    let pipeline = gpu.pipeline(&step_spec(noise_id, pop, guided))?;
    let params = Params::new(n, chunk * dims);
    let mut d = build(
        gpu,
        KERNEL,
        pipeline,
        LAYOUT,
        &params,
        &[
            Bind::Buffer(&a.state.buffer),
            Bind::Tensor(a.x_out),
            // Without a popped tensor, x_out stands in (`POP` is false, so the shader never writes
            // through this binding whatever the state's pop flag says): the shared
            // dummy may already be bound read-only as `noise`, and one dispatch cannot use a
            // buffer both ways.
            Bind::Tensor(a.popped.unwrap_or(a.x_out)),
            Bind::Tensor(x),
            Bind::Tensor(a.v),
            Bind::Tensor(a.delta),
            noise.map(Bind::Tensor).unwrap_or(Bind::Dummy),
            a.guide.map(Bind::Tensor).unwrap_or(Bind::Dummy),
        ],
        grid(KERNEL, gpu, params.workgroups())?,
    )?;
    let elems = rows * dims;
    // The step (euler / shift / cold) and the pop are the state's, so the label names only the
    // build: shape, noise source and whether a popped tensor is bound.
    d.label = format!(
        "flow[step {n}x{chunk}x{dims} {noise_name}{}{}]",
        if pop { " +popped" } else { "" },
        if guided { " +rtc" } else { "" }
    );
    d.flops = 2.0 * elems as f64;
    d.bytes = (4 * (3 * elems + if pop { chunk * dims } else { 0 })) as f64;
    if guided {
        // Guided ticks read the target and weights too (5 more flops per element).
        d.flops += 5.0 * elems as f64;
        d.bytes += (8 * elems) as f64;
    }
    Ok(d)
}

fn rng_dispatch(gpu: &Gpu, out: &Tensor, state: &FlowStateBuffer, bits: bool) -> Result<Dispatch> {
    let len = out.numel();
    if len == 0 {
        return Err(Error::launch(
            KERNEL,
            format!("noise output {:?} is empty", out.shape),
        ));
    }
    let params = Params::new(1, len);
    let mut d = build(
        gpu,
        KERNEL,
        gpu.pipeline(&rng_spec(bits))?,
        RNG_LAYOUT,
        &params,
        &[Bind::Buffer(&state.buffer), Bind::Tensor(out)],
        grid(KERNEL, gpu, params.workgroups())?,
    )?;
    d.label = format!(
        "flow[{} {len}]",
        if bits { "philox bits" } else { "gaussian" }
    );
    d.bytes = (4 * len) as f64;
    Ok(d)
}

/// Fills the f32 tensor `out` (any shape, unpadded) with N(0, 1) noise: element `e` (row-major)
/// is keyed by the state's (seed, tick) and `e`, as described in the module docs.
pub fn gaussian(gpu: &Gpu, out: &Tensor, state: &FlowStateBuffer) -> Result<Dispatch> {
    expect_f32(KERNEL, "noise output", out, &out.shape)?;
    rng_dispatch(gpu, out, state, false)
}

/// Fills the u32 tensor `out` with the raw Philox words behind [`gaussian`] (element `e` = word
/// `e % 4` of block `e / 4`): checks a GPU's integer path bit for bit.
pub fn philox_bits(gpu: &Gpu, out: &Tensor, state: &FlowStateBuffer) -> Result<Dispatch> {
    expect_u32(KERNEL, "bits output", out, out.numel())?;
    rng_dispatch(gpu, out, state, true)
}

const PHILOX_M: [u32; 2] = [0xD251_1F53, 0xCD9E_8D57];
const PHILOX_W: [u32; 2] = [0x9E37_79B9, 0xBB67_AE85];

/// Philox4x32-10 (Salmon et al., Random123), bit-exact with the shader.
pub fn philox4x32_10(counter: [u32; 4], key: [u32; 2]) -> [u32; 4] {
    let mulhilo = |m: u32, x: u32| {
        let p = m as u64 * x as u64;
        ((p >> 32) as u32, p as u32)
    };
    let (mut c, mut k) = (counter, key);
    for _ in 0..10 {
        let (hi0, lo0) = mulhilo(PHILOX_M[0], c[0]);
        let (hi1, lo1) = mulhilo(PHILOX_M[1], c[2]);
        c = [hi1 ^ c[1] ^ k[0], lo1, hi0 ^ c[3] ^ k[1], lo0];
        k = [
            k[0].wrapping_add(PHILOX_W[0]),
            k[1].wrapping_add(PHILOX_W[1]),
        ];
    }
    c
}

/// The shader's Box–Muller pair, evaluated in f64 from the same 24-bit uniforms.
fn box_muller(a: u32, b: u32) -> [f32; 2] {
    let two_neg24 = 1.0 / (1u64 << 24) as f64;
    let u1 = ((a >> 8) as f64 + 1.0) * two_neg24;
    let theta = std::f64::consts::TAU * ((b >> 8) as f64 * two_neg24 - 0.5);
    let r = (-2.0 * u1.ln()).sqrt();
    [(-r * theta.cos()) as f32, (-r * theta.sin()) as f32]
}

/// CPU twin of [`gaussian`]: `n` normals keyed by (seed, tick). The GPU's integers match exactly,
/// its normals only to a few f32 ULPs of `r`, since `log`/`sin`/`cos` differ between GPUs.
pub fn gaussian_ref(seed: u64, tick: u32, n: usize) -> Vec<f32> {
    let key = FlowState::new(seed, tick, 0).key;
    (0..n.div_ceil(4))
        .flat_map(|b| {
            let u = philox4x32_10([b as u32, tick, 0, 0], key);
            let [z0, z1] = box_muller(u[0], u[1]);
            let [z2, z3] = box_muller(u[2], u[3]);
            [z0, z1, z2, z3]
        })
        .take(n)
        .collect()
}

/// CPU twin of [`flow_step`] on `[N·C, A]` row-major data, for a dispatch built with `mode`'s noise
/// source (and `guide`, `[2, N·C, A]` packed, if bound) and run under `state` (its [`StepMode`],
/// pop flag and guidance). Returns `(x_out, popped)`:
/// `popped` is `y_0` (`[C, A]`) when `state.pop` is set — what a launch with a `popped` tensor
/// writes — and empty when it is clear (the launch leaves `popped` untouched).
///
/// # Panics
/// If `state` fails [`FlowState::check`] (the device never sees such a state).
pub fn flow_step_ref(
    x_in: &[f32],
    v: &[f32],
    delta: &[f32],
    n_slots: usize,
    mode: FlowMode<&[f32]>,
    state: &FlowState,
    guide: Option<&[f32]>,
) -> (Vec<f32>, Vec<f32>) {
    if let Err(e) = state.check() {
        panic!("{e}");
    }
    let slot_len = x_in.len() / n_slots;
    let n_valid = state.n_valid as usize;
    let total = x_in.len();
    let guided = |i: usize, x: f32, v: f32| -> f32 {
        match guide {
            Some(g) if state.guidance != 0.0 => {
                let x1 = x - state.guide_time * v;
                let err = (g[i] - x1) * g[total + i];
                v - state.guidance * err
            }
            _ => v,
        }
    };
    let y = |slot: usize| -> Vec<f32> {
        let range = slot * slot_len..(slot + 1) * slot_len;
        if slot >= n_valid {
            return vec![0.0; slot_len];
        }
        let base = range.start;
        x_in[range.clone()]
            .iter()
            .zip(&v[range])
            .enumerate()
            .map(|(e, (&x, &v))| x - delta[slot] * guided(base + e, x, v))
            .collect()
    };
    let fresh = || match mode.noise() {
        None => vec![0.0; slot_len],
        Some(Noise::Philox) => gaussian_ref(state.seed(), state.tick, slot_len),
        Some(Noise::Buffer(b)) => b.to_vec(),
    };
    let x_out: Vec<f32> = match state.step_mode().expect("checked above") {
        StepMode::Euler => (0..n_slots).flat_map(y).collect(),
        StepMode::Shift => (1..n_slots).flat_map(y).chain(fresh()).collect(),
        StepMode::Cold => (0..n_slots)
            .flat_map(|i| if i == n_valid { fresh() } else { y(i) })
            .collect(),
    };
    let popped = if state.pops() { y(0) } else { Vec::new() };
    (x_out, popped)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Known-answer vectors from Random123's `kat_vectors` for philox4x32-10.
    #[test]
    fn philox_matches_random123_known_answers() {
        let cases = [
            (
                [0; 4],
                [0; 2],
                [0x6627e8d5, 0xe169c58d, 0xbc57ac4c, 0x9b00dbd8],
            ),
            (
                [u32::MAX; 4],
                [u32::MAX; 2],
                [0x408f276d, 0x41c83b0e, 0xa20bc7c6, 0x6d5451fd],
            ),
            (
                [0x243f6a88, 0x85a308d3, 0x13198a2e, 0x03707344],
                [0xa4093822, 0x299f31d0],
                [0xd16cfe09, 0x94fdcceb, 0x5001e420, 0x24126ea1],
            ),
        ];
        for (ctr, key, want) in cases {
            assert_eq!(
                philox4x32_10(ctr, key),
                want,
                "counter {ctr:08x?} key {key:08x?}"
            );
        }
    }

    #[test]
    fn seed_splits_into_key_words() {
        let s = FlowState::new(0x0123_4567_89ab_cdef, 7, 3);
        assert_eq!(s.key, [0x89ab_cdef, 0x0123_4567]);
        assert_eq!(s.seed(), 0x0123_4567_89ab_cdef);
        assert_eq!(std::mem::size_of::<FlowState>(), 32);
        assert_eq!((s.mode, s.pop), (StepMode::Shift as u32, 1));
        assert_eq!(
            FlowState::cold(1, 2, 3).step_mode().unwrap(),
            StepMode::Cold
        );
        assert!(!FlowState::euler(1, 2, 3).pops());
    }
}
