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
        // The Vulkan loader's own complaints (no ICD, a missing JSON) reach wgpu-hal's debug
        // messenger as errors; without a driver they would bury the one-line CPU notice.
        .unwrap_or_else(|_| {
            tracing_subscriber::EnvFilter::new("info,wgpu_hal::vulkan::instance=off")
        });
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

/// The device `--backend` names: none for the CPU twins (`cpu`, or `auto` without an adapter).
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

pub fn demo_dir() -> flashvla::Result<PathBuf> {
    let mut candidates = Vec::new();
    if let Some(root) = std::env::var_os("CARGO_MANIFEST_DIR") {
        candidates.push(PathBuf::from(root).join("weights/demo"));
    }
    if let Ok(exe) = std::env::current_exe().and_then(|e| e.canonicalize()) {
        for dir in exe.ancestors().skip(1).take(4) {
            candidates.push(dir.join("weights/demo"));
        }
    }
    let mut refused = Vec::new();
    for c in &candidates {
        if !c.join("config.json").is_file() {
            continue;
        }
        match world_writable_ancestor(c) {
            None => return Ok(c.clone()),
            Some(w) => refused.push(format!(
                "{} (under world-writable {})",
                c.display(),
                w.display()
            )),
        }
    }
    Err(flashvla::Error::Input(format!(
        "no demo checkpoint found: looked in {}{}; pass --model/--checkpoint DIR",
        candidates
            .iter()
            .map(|c| c.display().to_string())
            .collect::<Vec<_>>()
            .join(", "),
        if refused.is_empty() {
            String::new()
        } else {
            format!("; refused {}", refused.join(", "))
        }
    )))
}

/// The first directory at or above `p` through which someone else could plant a checkpoint: one
/// anyone may write to, unless it is sticky (as /tmp is) and the entry under it on the way to `p`
/// is ours or root's, which nobody else can then replace (`mktemp -d` clones live there).
fn world_writable_ancestor(p: &std::path::Path) -> Option<PathBuf> {
    #[cfg(unix)]
    {
        use std::os::unix::fs::{MetadataExt, PermissionsExt};
        let p = p.canonicalize().ok()?;
        // Linux: /proc/self belongs to the process's effective user; elsewhere nobody is trusted
        // under a world-writable directory.
        let me = std::fs::metadata("/proc/self").map(|m| m.uid()).ok();
        let mut below: Option<&std::path::Path> = None;
        for a in p.ancestors() {
            let Ok(m) = std::fs::metadata(a) else {
                below = Some(a);
                continue;
            };
            let mode = m.permissions().mode();
            if mode & 0o002 != 0 {
                let protected = mode & 0o1000 != 0
                    && below
                        .and_then(|b| std::fs::metadata(b).ok())
                        .is_some_and(|b| b.uid() == 0 || Some(b.uid()) == me);
                if !protected {
                    return Some(a.to_path_buf());
                }
            }
            below = Some(a);
        }
        None
    }
    #[cfg(not(unix))]
    {
        let _ = p;
        None
    }
}

pub fn model_or_demo(dir: &Option<PathBuf>) -> flashvla::Result<PathBuf> {
    match dir {
        Some(d) => Ok(d.clone()),
        None => demo_dir(),
    }
}
