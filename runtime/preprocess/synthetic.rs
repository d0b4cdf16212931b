//! A synthetic observation stream for demos, benchmarks and parity checks: the same stream in
//! `flashvla run`, `flashvla serve`'s warm-up and the browser page (web/), so their actions can be
//! compared tick for tick.

use crate::model::Observation;

/// What a synthetic observation must fit: the policy's vocabulary, state and cameras.
#[derive(Clone)]
pub struct ObsShape {
    /// Prompt ids are drawn below this.
    pub vocab_size: usize,
    /// Raw state dims.
    pub state_dim: usize,
    /// Cameras and the side of their model-ready images (0 cameras: no vision tower).
    pub cameras: usize,
    /// See `cameras`.
    pub image_size: usize,
    /// The state's normalisation: synthetic states move in normalised units around its centre,
    /// so they stay inside the statistics whatever their scale (a feature constant in the
    /// training data, std 0, gets exactly its mean).
    pub state_norm: Option<crate::config::NormStats>,
}

impl ObsShape {
    /// The shape a policy config asks for.
    pub fn of_config(c: &crate::model::config::PolicyConfig) -> ObsShape {
        ObsShape {
            vocab_size: c.vocab_size,
            state_dim: c.state_dim,
            cameras: c.cameras.len(),
            image_size: c.vision.as_ref().map_or(0, |v| v.image_size),
            state_norm: Some(c.state_norm.clone()),
        }
    }
}

/// The synthetic observation stream: a fixed prompt, a slowly moving state and, for policies
/// with cameras, slowly drifting model-ready images.
pub fn synthetic_observation(shape: &ObsShape, tick: usize) -> Observation {
    let tokens = (0..12u32)
        .map(|i| (7 * i + 3) % shape.vocab_size as u32)
        .collect();
    let state = (0..shape.state_dim)
        .map(|i| {
            let z = (0.1 * tick as f32 + i as f32).sin() * 0.5;
            shape.state_norm.as_ref().map_or(z, |n| n.unnormalize(i, z))
        })
        .collect();
    let n = 3 * shape.image_size * shape.image_size;
    let images = (0..shape.cameras)
        .map(|c| {
            (0..n)
                .map(|i| ((i as f32 * 0.013) + c as f32 + 0.05 * tick as f32).sin() * 0.8)
                .collect()
        })
        .collect();
    Observation {
        images,
        tokens,
        state,
    }
}
