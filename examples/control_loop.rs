//! Embedding the shipped demo policy in a robot control loop: the policy and its streamer live in
//! the robot's own struct, move to the control thread, and tick at a fixed rate. A tick writes
//! its chunk into a preallocated buffer (no allocation per tick on Vulkan).
//!
//! `cargo run --example control_loop [-- --cpu]`

use flashvla::prelude::*;
use std::time::{Duration, Instant};

/// A robot app's state: it owns the streamer (no borrowed policy, no lifetimes).
struct Robot {
    stream: Streamer,
    state: Vec<f32>,
    chunk: Vec<f32>,
    action_dim: usize,
}

impl Robot {
    fn new(policy: &Policy) -> Result<Robot> {
        let cfg = policy.config();
        Ok(Robot {
            stream: policy.streamer(StreamOptions { seed: 7 })?,
            state: vec![0.0; cfg.state_dim],
            chunk: vec![0.0; cfg.stream.chunk_size * cfg.action_dim],
            action_dim: cfg.action_dim,
        })
    }

    /// One control period: observe, tick, execute the chunk's first action.
    fn step(&mut self, tick: usize) -> Result<Vec<f32>> {
        let obs = Observation {
            images: Vec::new(),
            tokens: b"pick up the cube\n"
                .iter()
                .map(|&b| u32::from(b))
                .collect(),
            state: self.state.clone(),
        };
        self.stream.observe(&obs)?;
        let is_chunk = self.stream.step_into(&mut self.chunk)?;
        let action = self.chunk[..self.action_dim].to_vec();
        // A simulated arm that follows its commands a little.
        for (s, a) in self.state.iter_mut().zip(&action) {
            *s += 0.1 * (a - *s) + 0.01 * (tick as f32).sin();
        }
        Ok(if is_chunk {
            action
        } else {
            vec![0.0; self.action_dim]
        })
    }
}

fn main() -> Result<()> {
    let demo = concat!(env!("CARGO_MANIFEST_DIR"), "/weights/demo");
    let device = if std::env::args().any(|a| a == "--cpu") {
        Device::CpuTwins
    } else {
        Device::Auto
    };
    let policy = Policy::builder(demo).device(device).load()?;
    let mut robot = Robot::new(&policy)?;
    // The robot moves to its control thread with everything it needs.
    let control = std::thread::spawn(move || -> Result<()> {
        let period = Duration::from_millis(20);
        let mut next = Instant::now();
        for tick in 0..12 {
            let action = robot.step(tick)?;
            println!("tick {tick:>2}: action {:.3?}", &action[..3]);
            next += period;
            if let Some(wait) = next.checked_duration_since(Instant::now()) {
                std::thread::sleep(wait);
            }
        }
        Ok(())
    });
    control.join().expect("the control thread panicked")
}
