//! `flashvla serve`: the openpi-protocol websocket server.

use crate::run::{synthetic_observation, ObsShape};
use crate::ui::demo_dir;
use flashvla::control::worker::{PolicySource, PolicyWorker, WorkerOptions};
use flashvla::serve::keys::KeyChoice;
use flashvla::serve::{ServeOptions, Server};
use flashvla::Backend;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(clap::Args)]
pub struct ServeArgs {
    /// Checkpoint directory; default: the shipped demo policy.
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    #[arg(long, default_value = "127.0.0.1")]
    host: String,
    /// 0 picks a free port (printed on the first line).
    #[arg(long, default_value_t = 8000)]
    port: u16,
    /// Observation key set: auto, libero, aloha, droid, or a JSON key-map file.
    #[arg(long, default_value = "auto")]
    keys: String,
    #[arg(long, value_enum, default_value_t = Backend::Gpu)]
    backend: Backend,
    /// Noise seed of every connection's stream.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Largest observation frame accepted, MiB.
    #[arg(long, default_value_t = 64)]
    max_message_mb: usize,
    /// Connections served at once (each holds its own decoder state).
    #[arg(long, default_value_t = 16)]
    max_connections: usize,
}

pub fn serve(a: ServeArgs) -> flashvla::Result<ExitCode> {
    let dir = a.checkpoint.clone().unwrap_or_else(demo_dir);
    let mut wopts = WorkerOptions::new(PolicySource::Dir(dir.clone()), a.backend);
    wopts.max_sessions = a.max_connections.max(1);
    let worker = PolicyWorker::spawn(wopts)?;
    // Compile every pipeline before the first client arrives (the first inference is otherwise
    // hundreds of milliseconds slower): one inference on a throwaway session.
    {
        let info = worker.info();
        let warm = worker.session(a.seed);
        let mut obs = synthetic_observation(ObsShape::of_info(info), 0);
        obs.tokens = flashvla::serve::keys::encode_prompt(info, "warm up", &obs.state)?;
        warm.infer(flashvla::control::worker::InferRequest { obs, noise: None })
            .wait()?;
    }
    let opts = ServeOptions {
        keys: KeyChoice::parse(&a.keys)?,
        max_message_bytes: a.max_message_mb.max(1) << 20,
        seed: a.seed,
        log: true,
    };
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    rt.block_on(async move {
        let info = worker.info().clone();
        let server = Server::bind(&format!("{}:{}", a.host, a.port), worker, opts).await?;
        let addr = server.local_addr()?;
        println!("listening on ws://{addr}");
        println!(
            "policy {} ({}, {:?}, {} x {} actions per request) on {}",
            dir.display(),
            info.family,
            info.mode,
            info.chunk_rows,
            info.action_dim,
            info.adapter
        );
        use std::io::Write;
        let _ = std::io::stdout().flush();
        tokio::select! {
            r = server.run() => r,
            _ = tokio::signal::ctrl_c() => {
                println!("interrupted, shutting down");
                Ok(())
            }
        }
    })?;
    Ok(ExitCode::SUCCESS)
}
