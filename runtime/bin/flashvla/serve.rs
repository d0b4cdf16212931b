//! `flashvla serve`: the openpi-protocol websocket server.

use crate::args::{age, count, seconds, BoundsArgs, RtcArgs};
use crate::run::{obs_shape_of_info, synthetic_observation};
use crate::ui::model_or_demo;
use flashvla::control::worker::{PolicySource, PolicyWorker, WorkerOptions};
use flashvla::serve::keys::KeyChoice;
use flashvla::serve::{ServeOptions, Server};
use flashvla::Backend;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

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
    #[arg(long, value_enum, default_value_t = Backend::Auto)]
    backend: Backend,
    /// Noise seed of every connection's stream.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Largest observation frame accepted, MiB.
    #[arg(long, default_value_t = 64, value_parser = count::<1, 4096>)]
    max_message_mb: usize,
    /// Most msgpack values in one frame (ndarrays count one each).
    #[arg(long, default_value_t = 1 << 18, value_parser = count::<1, { 1 << 26 }>)]
    max_elements: usize,
    /// Partly received frames held over all connections at once, MiB.
    #[arg(long, default_value_t = 256, value_parser = count::<1, 65536>)]
    max_buffered_mb: usize,
    /// Websocket sessions at once (each holds its own decoder state).
    #[arg(long, default_value_t = 16, value_parser = count::<1, 4096>)]
    max_connections: usize,
    /// Sockets still in their handshake at once; at the cap the oldest is closed.
    #[arg(long, default_value_t = 64, value_parser = count::<1, 65536>)]
    max_pending: usize,
    /// Seconds from accept to a finished upgrade.
    #[arg(long, default_value = "10", value_parser = seconds)]
    handshake_timeout_s: Duration,
    /// Seconds without a byte from the client (pings count) before it is disconnected.
    #[arg(long, default_value = "300", value_parser = seconds)]
    idle_timeout_s: Duration,
    /// Seconds a started frame has to arrive in full.
    #[arg(long, default_value = "30", value_parser = seconds)]
    read_timeout_s: Duration,
    /// Seconds a reply has to be taken by the client.
    #[arg(long, default_value = "30", value_parser = seconds)]
    write_timeout_s: Duration,
    /// When every session is taken, a newcomer evicts one idle (no request) for this long.
    #[arg(long, default_value = "30", value_parser = age)]
    evict_idle_s: Duration,
    /// A browser Origin allowed to connect (repeatable; `*` allows any). Without one, every
    /// request carrying an Origin header (every web page) is refused.
    #[arg(long = "allow-origin")]
    allow_origins: Vec<String>,
    /// Require a shared-secret token, read from this file (or FLASHVLA_SERVE_TOKEN): clients
    /// send `Authorization: Api-Key <token>` (openpi-client's api_key) or `Bearer <token>`.
    #[arg(long)]
    token_file: Option<PathBuf>,
    #[command(flatten)]
    bounds: BoundsArgs,
    #[command(flatten)]
    rtc: RtcArgs,
}

/// The serve token: `--token-file`, else FLASHVLA_SERVE_TOKEN, else none.
fn serve_token(file: &Option<PathBuf>) -> flashvla::Result<Option<String>> {
    let t = match file {
        Some(f) => Some(
            flashvla::fsio::read_to_string(f, flashvla::fsio::Kind::Token)
                .map_err(|e| flashvla::Error::Config(format!("--token-file: {e}")))?,
        ),
        None => std::env::var("FLASHVLA_SERVE_TOKEN").ok(),
    };
    Ok(t.map(|t| t.trim().to_string()))
}

pub fn serve(a: ServeArgs) -> flashvla::Result<ExitCode> {
    // The files flags name are read first: a bad one fails before the policy loads.
    let keys = KeyChoice::parse(&a.keys)?;
    let token = serve_token(&a.token_file)?;
    let dir = model_or_demo(&a.checkpoint)?;
    let mut wopts = WorkerOptions::new(PolicySource::Dir(dir.clone()), a.backend);
    // One more than the connections: the warm-up session below, closed before serving.
    wopts.max_sessions = a.max_connections + 1;
    wopts.action_bounds = a.bounds.choice()?;
    wopts.rtc = a.rtc.config();
    let worker = PolicyWorker::spawn(wopts)?;
    // Compile every pipeline before the first client arrives (the first inference is otherwise
    // hundreds of milliseconds slower): one inference on a throwaway session.
    {
        let info = worker.info();
        let warm = worker.session(a.seed);
        let mut obs = synthetic_observation(&obs_shape_of_info(info), 0);
        obs.tokens = flashvla::serve::keys::encode_prompt(info, "warm up", &obs.state)?;
        warm.infer(flashvla::control::worker::InferRequest::new(obs))
            .wait()?;
    }
    let opts = ServeOptions {
        keys,
        // In range by clap: 4096 MiB at most, so this cannot wrap.
        max_message_bytes: a.max_message_mb << 20,
        max_elements: a.max_elements,
        max_buffered_bytes: a.max_buffered_mb << 20,
        max_connections: a.max_connections,
        max_pending: a.max_pending,
        handshake_timeout: a.handshake_timeout_s,
        idle_timeout: a.idle_timeout_s,
        read_timeout: a.read_timeout_s,
        write_timeout: a.write_timeout_s,
        evict_idle_after: a.evict_idle_s,
        allowed_origins: a.allow_origins.clone(),
        token,
        seed: a.seed,
        log: true,
    };
    opts.validate()?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let opts_token_set = opts.token.is_some();
    rt.block_on(async move {
        let info = worker.info().clone();
        let server = Server::bind(&format!("{}:{}", a.host, a.port), worker, opts).await?;
        let addr = server.local_addr()?;
        // A server outlives whoever reads its stdout: a closed pipe must not end it (println!
        // would panic on EPIPE), so these writes ignore errors.
        use std::io::Write;
        let mut out = std::io::stdout();
        let _ = writeln!(out, "listening on ws://{addr}");
        if opts_token_set {
            let _ = writeln!(
                out,
                "clients must send the token (Authorization: Api-Key <token>)"
            );
        }
        let _ = writeln!(
            out,
            "policy {} ({}, {:?}, {} x {} actions per request) on {}",
            dir.display(),
            info.family,
            info.mode,
            info.chunk_rows,
            info.action_dim,
            info.adapter
        );
        let _ = out.flush();
        tokio::select! {
            r = server.run() => r,
            _ = tokio::signal::ctrl_c() => {
                let _ = writeln!(std::io::stdout(), "interrupted, shutting down");
                Ok(())
            }
        }
    })?;
    Ok(ExitCode::SUCCESS)
}
