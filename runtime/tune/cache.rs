//! The tuning cache: one JSON file per device under the user's cache directory, holding the
//! tuning measured there and what it was measured for. A file that does not parse, or whose key
//! no longer matches (another driver, wgpu or flashvla version, another shape set), is ignored
//! with a warning and replaced by the next measurement.

use crate::error::{Error, Result};
use crate::gpu::{Gpu, Tuning};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// What a cached tuning is valid for: the adapter as the driver reports it, the versions of the
/// code that measured it, and the shapes it was measured at.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CacheKey {
    /// PCI vendor id (0 where the backend has none).
    pub vendor: u32,
    /// PCI device id.
    pub device: u32,
    /// The adapter's name.
    pub name: String,
    /// The graphics API.
    pub backend: String,
    /// The driver and its version string.
    pub driver: String,
    /// The driver's own information (Mesa's and LLVM's versions for lavapipe).
    pub driver_info: String,
    /// wgpu's version (pinned in Cargo.toml).
    pub wgpu: String,
    /// flashvla's version and the candidate set's revision: new kernels make old measurements
    /// stale.
    pub flashvla: String,
    /// [`super::ShapeSet::fingerprint`] of the shapes it was measured at.
    pub shapes: String,
}

/// The candidate set's revision, part of the key's `flashvla` field: raised whenever variants or
/// `Tuning` fields are added, so a cache measured before them is stale rather than unreadable
/// (2: the GPU-class GEMMs and the per-row-class linear choice).
const TUNING_FORMAT: u32 = 2;

/// wgpu's version, as Cargo.toml pins it.
const WGPU_VERSION: &str = "30.0.2";

impl CacheKey {
    /// The key of `gpu` measured at the shape set with `fingerprint`.
    pub fn of(gpu: &Gpu, fingerprint: &str) -> CacheKey {
        let i = gpu.info();
        CacheKey {
            vendor: i.vendor,
            device: i.device,
            name: i.name.clone(),
            backend: format!("{:?}", i.backend),
            driver: i.driver.clone(),
            driver_info: i.driver_info.clone(),
            wgpu: WGPU_VERSION.into(),
            flashvla: format!("{} tuning-{TUNING_FORMAT}", env!("CARGO_PKG_VERSION")),
            shapes: fingerprint.into(),
        }
    }

    /// The file name for this device (not the shapes: one file per device, replaced when a new
    /// shape set is measured).
    fn file_name(&self) -> String {
        let id = format!(
            "{}|{}|{}|{}|{}",
            self.vendor, self.device, self.name, self.backend, self.driver
        );
        format!("tuning-{:016x}.json", super::fnv1a(id.as_bytes()))
    }
}

/// One cache file.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CacheEntry {
    /// What it is valid for.
    pub key: CacheKey,
    /// The shape set's name (a preset, a checkpoint, or `generic`).
    pub shape_set: String,
    /// The tuning.
    pub tuning: Tuning,
    /// Whether every candidate was measured within the budget (else the rest kept defaults).
    pub complete: bool,
}

/// The directory tunings are cached in: `FLASHVLA_CACHE_DIR`, else the platform's user cache
/// directory (`$XDG_CACHE_HOME` or `~/.cache` on Linux, `~/Library/Caches` on macOS,
/// `%LOCALAPPDATA%` on Windows) + `flashvla`. `None` where there is none.
pub fn cache_dir() -> Option<PathBuf> {
    if let Some(d) = std::env::var_os("FLASHVLA_CACHE_DIR").filter(|d| !d.is_empty()) {
        return Some(PathBuf::from(d));
    }
    dirs::cache_dir().map(|d| d.join("flashvla"))
}

/// The cache file for `key` in `dir`.
pub fn path_in(dir: &Path, key: &CacheKey) -> PathBuf {
    dir.join(key.file_name())
}

/// Why a cache file was not used.
#[derive(Debug, PartialEq, Eq)]
pub enum Miss {
    /// No file.
    Absent,
    /// It did not parse (the message says where).
    Corrupt(String),
    /// It parsed, but for another key (the first field that differs).
    Stale(String),
}

/// Reads the tuning cached at `path` for `key`: the same device, driver and versions, and, where
/// `shapes` names a fingerprint, the same shape set.
pub fn load(
    path: &Path,
    key: &CacheKey,
    shapes: Option<&str>,
) -> std::result::Result<CacheEntry, Miss> {
    // Small and ours, but a cache directory is writable by others on some setups: a regular
    // file, bounded (fsio).
    if std::fs::metadata(path).is_err() {
        return Err(Miss::Absent);
    }
    let text = crate::fsio::read_to_string(path, crate::fsio::Kind::TuningCache)
        .map_err(|e| Miss::Corrupt(e.to_string()))?;
    // The key first: a cache written before a tuning field existed is stale, not corrupt.
    let value: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| Miss::Corrupt(e.to_string()))?;
    let k: CacheKey = value
        .get("key")
        .cloned()
        .ok_or_else(|| Miss::Corrupt("no key".into()))
        .and_then(|v| serde_json::from_value(v).map_err(|e| Miss::Corrupt(e.to_string())))?;
    let k = &k;
    let differs = [
        ("vendor", k.vendor != key.vendor),
        ("device", k.device != key.device),
        ("name", k.name != key.name),
        ("backend", k.backend != key.backend),
        (
            "driver",
            k.driver != key.driver || k.driver_info != key.driver_info,
        ),
        ("wgpu", k.wgpu != key.wgpu),
        ("flashvla", k.flashvla != key.flashvla),
        ("shapes", shapes.is_some_and(|s| k.shapes != s)),
    ];
    match differs.iter().find(|(_, d)| *d) {
        Some((field, _)) => Err(Miss::Stale(format!("{field} differs"))),
        None => serde_json::from_value(value).map_err(|e| Miss::Corrupt(e.to_string())),
    }
}

/// Writes `entry` to `path` through [`crate::fsio::write_file`] (a temporary file created
/// exclusively in the same directory, then a rename: a reader sees the old file or the new one,
/// never half of one).
pub fn store(path: &Path, entry: &CacheEntry) -> Result<()> {
    let dir = path.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir)
        .map_err(|e| Error::Device(format!("tuning cache {}: {e}", dir.display())))?;
    let text = serde_json::to_string_pretty(entry)
        .map_err(|e| Error::Device(format!("tuning cache: {e}")))?;
    crate::fsio::write_file(path, text.as_bytes())
        .map_err(|e| Error::Device(format!("tuning cache: {e}")))
}
