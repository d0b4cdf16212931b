//! What every subcommand shares: logging, progress bars, opening the device and loading a policy.

use flashvla::{Backend, Device, Gpu, Policy};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

/// Log lines (the library's `tracing` events) on stderr, `info` and up unless `RUST_LOG` says
/// otherwise.
pub fn init_logging() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_target(false)
        .try_init();
}

/// A progress bar on stderr (hidden when stderr is not a terminal).
pub fn bar(len: u64, what: &str) -> ProgressBar {
    let b = ProgressBar::new(len);
    b.set_style(
        ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} {elapsed}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    b.set_message(what.to_string());
    b
}

/// A spinner on stderr for work without a count.
pub fn spinner(what: &str) -> ProgressBar {
    let s = ProgressBar::new_spinner();
    s.set_message(what.to_string());
    s.enable_steady_tick(Duration::from_millis(120));
    s
}

/// The device for `--backend gpu`, none for `--backend cpu` (the CPU twins).
pub fn open_gpu(b: Backend) -> flashvla::Result<Option<Arc<Gpu>>> {
    Device::from(b).open()
}

/// Loads `dir` for `--backend`, with a progress bar over its tensors.
pub fn load_policy(dir: &Path, backend: Backend) -> flashvla::Result<Policy> {
    load_with(dir, Device::from(backend))
}

/// Loads `dir` on `device`, with a progress bar over its tensors.
pub fn load_with(dir: &Path, device: Device) -> flashvla::Result<Policy> {
    let b = bar(0, "loading");
    let progress = b.clone();
    let policy = Policy::builder(dir)
        .device(device)
        .on_progress(move |p| {
            progress.set_length(p.total as u64);
            progress.set_position(p.done as u64);
        })
        .load();
    b.finish_and_clear();
    policy
}

/// The shipped demo checkpoint.
pub fn demo_dir() -> PathBuf {
    let local = PathBuf::from("weights/demo");
    if local.join("config.json").exists() {
        local
    } else {
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("weights/demo")
    }
}
