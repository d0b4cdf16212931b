//! The async controller (horizon E, delay d) over the demo policy: inference runs on the worker
//! thread while the robot loop keeps executing the current chunk.
//!
//! `cargo run --example async_controller [-- --cpu]`

use flashvla::control::worker::PolicySource;
use flashvla::control::ActionSource;
use flashvla::prelude::*;
use std::time::Duration;

fn main() -> Result<()> {
    let demo = concat!(env!("CARGO_MANIFEST_DIR"), "/weights/demo");
    let backend = if std::env::args().any(|a| a == "--cpu") {
        Backend::Cpu
    } else {
        Backend::Gpu
    };
    let worker = PolicyWorker::spawn(WorkerOptions::new(PolicySource::Dir(demo.into()), backend))?;
    let info = worker.info().clone();
    // Execute 5 actions per chunk; launch the next inference 1 action before the boundary.
    let mut opts = ControlOptions::new(5, 1);
    opts.period = Some(Duration::from_millis(33));
    let mut ctl = Controller::new(&worker, opts)?;
    let mut counts = [0usize; 4];
    for step in 0..40 {
        let obs = Observation {
            images: Vec::new(),
            tokens: info
                .preprocessor
                .tokens("stack the blocks", &vec![0.0; info.state_dim])?,
            state: (0..info.state_dim)
                .map(|i| (0.1 * step as f32 + i as f32).sin())
                .collect(),
        };
        let action = ctl.act(&obs)?;
        counts[match action.source {
            ActionSource::Policy => 0,
            ActionSource::ColdHold => 1,
            ActionSource::DeadlineMiss => 2,
            ActionSource::Fault => 3,
        }] += 1;
        std::thread::sleep(Duration::from_millis(33));
    }
    let r = ctl.metrics().report();
    println!(
        "{} steps: {} policy actions, {} cold-start holds, {} deadline misses, {} faults; {} inferences",
        r.steps, counts[0], counts[1], counts[2], counts[3], r.inferences
    );
    Ok(())
}
