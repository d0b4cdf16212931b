//! The one way flashvla reads a file a checkpoint or a flag names, and the one way it writes a
//! file.
//!
//! Reads ([`read`], [`read_to_string`], [`open_regular`]) refuse anything but a regular file
//! before opening it (a FIFO would block the process, `/dev/zero` would grow it without bound),
//! open with `O_NONBLOCK` on unix so a FIFO swapped in after the check cannot block either, check
//! the opened file again, and read at most the [`Kind`]'s byte limit. The error names the file
//! and the limit. [`inside`] keeps a path a checkpoint names within the checkpoint.
//!
//! Writes ([`write_file`]) replace a regular file (or create a new one) through a temporary file
//! created exclusively under an unpredictable name in the target's directory, then a rename, so
//! a failed write never leaves a half-written file and a link planted at the temporary name is
//! never followed. A FIFO or a character device (`/dev/null`, a terminal, a pipe) is written in
//! place — never replaced by a regular file; block devices, sockets and directories are refused.

use crate::error::{Error, Result};
use std::fs::{File, Metadata, OpenOptions};
use std::io::{Read, Write};
use std::path::{Component, Path, PathBuf};

const MIB: u64 = 1 << 20;

/// What a file holds, which sets its byte limit and how errors about it read.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    /// A checkpoint's `model.safetensors`: mapped rather than read, so no limit.
    Model,
    /// A `config.json` (flashvla's, LeRobot's, openpi's, an HF VLM's) or `flashvla.json`.
    ConfigJson,
    /// LeRobot's `policy_preprocessor.json` / `policy_postprocessor.json`.
    ProcessorJson,
    /// A processor step's `state_file` (normalisation statistics, safetensors).
    StateFile,
    /// openpi's `norm_stats.json`.
    Stats,
    /// An HF `tokenizer.json`.
    Tokenizer,
    /// `serve --keys`: a JSON key map.
    KeyMap,
    /// `serve --token-file`: the shared secret.
    Token,
    /// `--action-bounds`: a JSON `{"low", "high"}`.
    Bounds,
    /// `predict --inputs` (its limit is the caller's, `--max-inputs-mb`).
    Inputs,
    /// A kernel tuning cache file (`runtime/tune/cache.rs`).
    TuningCache,
}

impl Kind {
    /// The most bytes a file of this kind may hold. Each is far above any real file of the kind
    /// (a PaliGemma tokenizer.json is ~17 MB, statistics a few KB) and far below what hurts.
    pub const fn limit(self) -> u64 {
        match self {
            Kind::Model => u64::MAX,
            Kind::ConfigJson | Kind::ProcessorJson | Kind::Stats => 16 * MIB,
            Kind::StateFile => 64 * MIB,
            Kind::Tokenizer => 128 * MIB,
            Kind::KeyMap | Kind::Bounds | Kind::TuningCache => MIB,
            Kind::Token => 64 << 10,
            Kind::Inputs => 256 * MIB,
        }
    }

    /// The kind in words, for errors.
    pub const fn what(self) -> &'static str {
        match self {
            Kind::Model => "model weights",
            Kind::ConfigJson => "config files",
            Kind::ProcessorJson => "processor files",
            Kind::StateFile => "processor state files",
            Kind::Stats => "statistics files",
            Kind::Tokenizer => "tokenizer files",
            Kind::KeyMap => "key maps (--keys)",
            Kind::Token => "token files (--token-file)",
            Kind::Bounds => "action bounds (--action-bounds)",
            Kind::Inputs => "inputs (--max-inputs-mb)",
            Kind::TuningCache => "tuning caches",
        }
    }

    /// Files a checkpoint holds report as checkpoint errors; files a flag names as input errors.
    fn error(self, path: &Path, message: impl std::fmt::Display) -> Error {
        match self {
            Kind::Model
            | Kind::ConfigJson
            | Kind::ProcessorJson
            | Kind::StateFile
            | Kind::Stats
            | Kind::Tokenizer => Error::Checkpoint {
                path: path.display().to_string(),
                message: message.to_string(),
            },
            Kind::KeyMap | Kind::Token | Kind::Bounds | Kind::Inputs | Kind::TuningCache => {
                Error::Input(format!("{}: {message}", path.display()))
            }
        }
    }
}

/// What a non-regular file is, in words (`None` for a regular file).
fn not_regular(m: &Metadata) -> Option<&'static str> {
    let t = m.file_type();
    if t.is_file() {
        return None;
    }
    if t.is_dir() {
        return Some("a directory");
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        if t.is_fifo() {
            return Some("a FIFO");
        }
        if t.is_char_device() {
            return Some("a character device");
        }
        if t.is_block_device() {
            return Some("a block device");
        }
        if t.is_socket() {
            return Some("a socket");
        }
    }
    Some("not a regular file")
}

/// Opens `path` for reading, refusing anything but a regular file (links to one are followed):
/// checked before opening, opened non-blocking on unix, checked again once open. For a file that
/// is mapped rather than read (model.safetensors); errors are `kind`'s.
pub fn open_regular(path: &Path, kind: Kind) -> Result<File> {
    let refuse = |what: &str| {
        kind.error(
            path,
            format!("is {what}, not a regular file; refusing to read it"),
        )
    };
    let meta = std::fs::metadata(path).map_err(|e| kind.error(path, e))?;
    if let Some(what) = not_regular(&meta) {
        return Err(refuse(what));
    }
    let mut o = OpenOptions::new();
    o.read(true);
    // A FIFO swapped in between the check and the open must not block the open.
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt;
        o.custom_flags(libc::O_NONBLOCK);
    }
    let f = o.open(path).map_err(|e| kind.error(path, e))?;
    let meta = f.metadata().map_err(|e| kind.error(path, e))?;
    if let Some(what) = not_regular(&meta) {
        return Err(refuse(what));
    }
    Ok(f)
}

/// Reads the regular file `path` whole, at most `kind`'s [`Kind::limit`] bytes.
pub fn read(path: &Path, kind: Kind) -> Result<Vec<u8>> {
    read_limited(path, kind, kind.limit())
}

/// [`read`] with the caller's limit (a flag's, such as `--max-inputs-mb`).
pub fn read_limited(path: &Path, kind: Kind, limit: u64) -> Result<Vec<u8>> {
    let f = open_regular(path, kind)?;
    let too_big = || {
        kind.error(
            path,
            format!("is larger than the {limit}-byte limit on {}", kind.what()),
        )
    };
    // The size is checked up front (a huge sparse file is refused without reading it) and the
    // read bounded too (the file may grow meanwhile).
    if f.metadata().map(|m| m.len() > limit).unwrap_or(false) {
        return Err(too_big());
    }
    let mut bytes = Vec::new();
    f.take(limit.saturating_add(1))
        .read_to_end(&mut bytes)
        .map_err(|e| kind.error(path, e))?;
    if bytes.len() as u64 > limit {
        return Err(too_big());
    }
    Ok(bytes)
}

/// [`read`] as UTF-8 text.
pub fn read_to_string(path: &Path, kind: Kind) -> Result<String> {
    String::from_utf8(read(path, kind)?).map_err(|e| kind.error(path, format!("not UTF-8: {e}")))
}

/// `dir.join(name)` for a path a checkpoint file names (a processor's `state_file`, a tokenizer
/// directory), refused unless it stays inside `dir`: no absolute path, no `..`, and no directory
/// link out of `dir` ([`within`]). `what` names the field for the error. A path the user gives on
/// the command line needs no such check.
pub fn inside(dir: &Path, name: &str, what: &str) -> Result<PathBuf> {
    let refuse = |why: &str| Error::Checkpoint {
        path: dir.display().to_string(),
        message: format!("{what} {name:?} {why}; it must name a file inside the checkpoint"),
    };
    let rel = Path::new(name);
    if rel
        .components()
        .any(|c| !matches!(c, Component::Normal(_) | Component::CurDir))
    {
        return Err(refuse("is absolute or climbs out with `..`"));
    }
    let joined = dir.join(rel);
    if !within(dir, &joined) {
        return Err(refuse("leads out of it through a directory link"));
    }
    Ok(joined)
}

/// Whether `path`'s directory, links resolved, lies inside `dir` (true where either does not
/// exist: nothing to follow). The file itself may be a link: the HF hub's cache links every file
/// of a snapshot to a blob outside it, and what it reaches is read as a regular file under its
/// kind's limit anyway.
pub fn within(dir: &Path, path: &Path) -> bool {
    let parent = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    match (dir.canonicalize(), parent.canonicalize()) {
        (Ok(base), Ok(real)) => real.starts_with(base),
        _ => true,
    }
}

/// Writes `bytes` to `path`. A regular file or a new path: a temporary file created exclusively
/// (`O_EXCL`, so a link planted at its name is never followed) under an unpredictable name beside
/// the target, renamed into place once written and synced; a link to a regular file has its
/// target replaced, the link kept. A FIFO or a character device is written in place, never
/// replaced. Block devices, sockets and directories are refused.
pub fn write_file(path: &Path, bytes: &[u8]) -> Result<()> {
    let err =
        |e: &dyn std::fmt::Display| Error::Input(format!("cannot write {}: {e}", path.display()));
    // `metadata` follows links: what matters is the object the path ends at.
    let target = match std::fs::metadata(path) {
        Ok(m) => match not_regular(&m) {
            None => path.canonicalize().map_err(|e| err(&e))?,
            Some(what) => return write_in_place(path, &m, what, bytes),
        },
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            if std::fs::symlink_metadata(path).is_ok() {
                return Err(err(
                    &"it is a link to nothing; refusing to replace the link",
                ));
            }
            path.to_path_buf()
        }
        Err(e) => return Err(err(&e)),
    };
    let dir = match target.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let name = target
        .file_name()
        .ok_or_else(|| err(&"the path names no file"))?
        .to_string_lossy()
        .into_owned();
    let (tmp, mut f) = create_temp(&dir, &name).map_err(|e| err(&e))?;
    // A replaced file keeps its permissions (a private 0600 output stays private).
    let keep = std::fs::metadata(&target).map(|m| m.permissions());
    let written = keep
        .map_or(Ok(()), |p| f.set_permissions(p))
        .and_then(|()| f.write_all(bytes))
        .and_then(|()| f.sync_all())
        .and_then(|()| std::fs::rename(&tmp, &target));
    if let Err(e) = written {
        let _ = std::fs::remove_file(&tmp);
        return Err(err(&e));
    }
    Ok(())
}

/// A FIFO or character device written into as it is (a FIFO blocks until a reader opens it, as
/// any writer's would). Anything else non-regular is refused.
fn write_in_place(path: &Path, m: &Metadata, what: &str, bytes: &[u8]) -> Result<()> {
    let refuse = || {
        Error::Input(format!(
            "cannot write {}: it is {what}; refusing to write to it or replace it",
            path.display()
        ))
    };
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        let t = m.file_type();
        if t.is_fifo() || t.is_char_device() {
            let err = |e: std::io::Error| {
                Error::Input(format!("cannot write {} ({what}): {e}", path.display()))
            };
            // No create, no truncate: the object must be the one just checked, not a new file.
            let mut f = OpenOptions::new().write(true).open(path).map_err(err)?;
            let now = f.metadata().map_err(err)?.file_type();
            if !(now.is_fifo() || now.is_char_device()) {
                return Err(refuse());
            }
            return f.write_all(bytes).and_then(|()| f.flush()).map_err(err);
        }
    }
    let _ = (m, bytes);
    Err(refuse())
}

/// A new file `.<name>.<random>.tmp` in `dir`, created exclusively; retried on a name collision.
fn create_temp(dir: &Path, name: &str) -> std::io::Result<(PathBuf, File)> {
    let mut last = None;
    for _ in 0..16 {
        let tmp = dir.join(format!(".{name}.{:016x}.tmp", unpredictable()));
        match OpenOptions::new().write(true).create_new(true).open(&tmp) {
            Ok(f) => return Ok((tmp, f)),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => last = Some(e),
            Err(e) => return Err(e),
        }
    }
    Err(last.expect("the loop ran"))
}

/// 64 bits no other process can guess: std's `RandomState` is keyed from the OS's randomness
/// once per thread; the time, the process id and a counter make every call differ.
fn unpredictable() -> u64 {
    use std::hash::{BuildHasher, Hasher};
    use std::sync::atomic::{AtomicU64, Ordering};
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write_u64(COUNTER.fetch_add(1, Ordering::Relaxed));
    h.write_u32(std::process::id());
    if let Ok(t) = web_time::SystemTime::now().duration_since(web_time::UNIX_EPOCH) {
        h.write_u128(t.as_nanos());
    }
    h.finish()
}
