//! Checkpoints: a directory with `config.json` and `model.safetensors` (memory-mapped; f32, bf16
//! or f16 tensors), in flashvla's canonical names or a LeRobot / openpi layout mapped onto them
//! ([`crate::families`]). Opening is strict: a tensor the schema ([`mod@super::schema`]) needs that is
//! missing, a tensor nobody uses, or a wrong shape is an error that names every key.

use super::schema::schema;
use crate::config::PolicyConfig;
use crate::error::{Error, Result};
use crate::floats::decode_floats;
use crate::fsio;
use crate::gpu::DType;
use half::{bf16, f16};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

/// Tensors a checkpoint may carry that flashvla knowingly ignores.
fn known_unused(name: &str) -> bool {
    name.ends_with("lm_head.weight") || name == "vlm.norm.weight" || name.starts_with("unused.")
}

struct Entry {
    dtype: DType,
    shape: Vec<usize>,
    start: usize,
    end: usize,
}

/// An opened checkpoint: its config and its memory-mapped tensors, validated against the schema.
pub struct Checkpoint {
    /// The directory.
    pub dir: PathBuf,
    /// The config (translated for LeRobot / openpi layouts).
    pub config: PolicyConfig,
    /// For layouts translated from LeRobot: how its prompts are built.
    pub prompt: Option<crate::families::PromptInfo>,
    map: Bytes,
    entries: HashMap<String, Entry>,
}

/// A checkpoint's tensor bytes: the mapped file, or bytes handed over (the browser fetches them).
enum Bytes {
    #[cfg(not(target_arch = "wasm32"))]
    Mapped(memmap2::Mmap),
    Owned(Vec<u8>),
}

impl std::ops::Deref for Bytes {
    type Target = [u8];
    fn deref(&self) -> &[u8] {
        match self {
            #[cfg(not(target_arch = "wasm32"))]
            Bytes::Mapped(m) => m,
            Bytes::Owned(v) => v,
        }
    }
}

fn ckpt_err(path: &Path, message: impl std::fmt::Display) -> Error {
    Error::Checkpoint {
        path: path.display().to_string(),
        message: message.to_string(),
    }
}

impl Checkpoint {
    /// Opens and validates the checkpoint in `dir`. A folder the LeRobot plugin saved while
    /// fine-tuning (`type: flashvla`, its `init` naming `flashvla_checkpoint/` beside it) opens
    /// the checkpoint it names.
    pub fn open(dir: impl AsRef<Path>) -> Result<Checkpoint> {
        Checkpoint::open_following(dir.as_ref().to_path_buf(), true)
    }

    fn open_following(dir: PathBuf, follow: bool) -> Result<Checkpoint> {
        let cfg_path = dir.join("config.json");
        let text = fsio::read_to_string(&cfg_path, fsio::Kind::ConfigJson)?;
        let raw: serde_json::Value = serde_json::from_str(&text)
            .map_err(|e| ckpt_err(&cfg_path, format!("not JSON: {e}")))?;
        if raw.get("type").and_then(|t| t.as_str()) == Some("flashvla") {
            return Checkpoint::open_plugin_folder(&dir, &raw, follow);
        }
        let (config, prompt, layout) = crate::families::open_config(&dir, &text, &raw)?;
        super::schema::check_sizes(&config)?;
        let st_path = dir.join("model.safetensors");
        #[cfg(not(target_arch = "wasm32"))]
        let map = {
            // Regular files only (a FIFO would block, a device map garbage); no size cap: the
            // file is mapped, not read.
            let file = fsio::open_regular(&st_path, fsio::Kind::Model)?;
            // SAFETY: the file is opened read-only; a checkpoint rewritten while mapped is the
            // caller's problem, as with every mmap-based loader.
            Bytes::Mapped(unsafe { memmap2::Mmap::map(&file) }.map_err(|e| ckpt_err(&st_path, e))?)
        };
        #[cfg(target_arch = "wasm32")]
        let map = Bytes::Owned(fsio::read(&st_path, fsio::Kind::Model)?);
        let mut ck = Checkpoint::index(dir, config, prompt, layout, map)?;
        let family = crate::families::of(ck.config.family);
        let config = family.with_storage(ck.config.clone(), &|n| ck.dtype(n).ok());
        ck.config = config;
        Ok(ck)
    }

    /// A checkpoint from bytes already in memory: a canonical `config.json`'s text and the
    /// The checkpoint a LeRobot-plugin config names: `init` (a fine-tune's own checkpoint) or
    /// `checkpoint`, relative and inside `dir`, and not itself a plugin folder.
    fn open_plugin_folder(dir: &Path, raw: &serde_json::Value, follow: bool) -> Result<Checkpoint> {
        let cfg_path = dir.join("config.json");
        let named = ["init", "checkpoint"]
            .iter()
            .find_map(|k| raw.get(*k).and_then(|v| v.as_str()).map(|v| (*k, v)));
        let (key, name) = match (follow, named) {
            (true, Some(n)) => n,
            (false, _) => return Err(ckpt_err(
                &cfg_path,
                "a flashvla plugin folder names another plugin folder; name the checkpoint itself",
            )),
            (true, None) => return Err(ckpt_err(
                &cfg_path,
                "a flashvla plugin config with neither `init` nor `checkpoint`: nothing to load",
            )),
        };
        let target = fsio::inside(dir, name, key).map_err(|_| {
            ckpt_err(
                &cfg_path,
                format!("`{key}` {name:?} is not a folder inside this one: open that checkpoint directly"),
            )
        })?;
        Checkpoint::open_following(target, false)
    }

    /// `model.safetensors` bytes, checked as [`Checkpoint::open`] checks a directory. This is how
    /// the browser loads a policy it fetched. LeRobot and openpi layouts need the files beside
    /// their config (statistics, prompt settings) and are refused: convert them to flashvla's
    /// canonical layout first.
    pub fn from_bytes(config_json: &str, safetensors: Vec<u8>) -> Result<Checkpoint> {
        let dir = PathBuf::from("(in memory)");
        let cfg_path = dir.join("config.json");
        let raw: serde_json::Value = serde_json::from_str(config_json)
            .map_err(|e| ckpt_err(&cfg_path, format!("not JSON: {e}")))?;
        if raw.get("type").is_some() || raw.get("family").is_none() {
            return Err(ckpt_err(
                &cfg_path,
                "from bytes only flashvla's canonical config loads (it has a `family`); a \
                 LeRobot or openpi checkpoint needs the files beside its config: load it from \
                 its directory",
            ));
        }
        let config = PolicyConfig::from_json(config_json)?;
        crate::families::validate(&config)?;
        super::schema::check_sizes(&config)?;
        use crate::families::Layout;
        Checkpoint::index(
            dir,
            config,
            None,
            Layout::Canonical,
            Bytes::Owned(safetensors),
        )
    }

    /// Indexes and validates the tensors in `map` against `config`'s schema.
    fn index(
        dir: PathBuf,
        config: PolicyConfig,
        prompt: Option<crate::families::PromptInfo>,
        layout: crate::families::Layout,
        map: Bytes,
    ) -> Result<Checkpoint> {
        let st_path = dir.join("model.safetensors");
        let (header, meta) = safetensors::SafeTensors::read_metadata(&map).map_err(|e| {
            let why = match e {
                safetensors::SafeTensorError::MetadataIncompleteBuffer => format!(
                    "truncated: its header describes more bytes than the file's {}",
                    map.len()
                ),
                e => format!("not a valid safetensors file ({e:?})"),
            };
            ckpt_err(&st_path, why)
        })?;
        let data_start = 8 + header;
        let mut entries = HashMap::new();
        let mut stored_as: HashMap<String, String> = HashMap::new();
        for (stored, info) in meta.tensors() {
            // Unknown LeRobot names keep their stored name and are reported as unexpected.
            let name =
                crate::families::canonical_name(layout, &stored).unwrap_or_else(|| stored.clone());
            let dtype = match info.dtype {
                safetensors::Dtype::F32 => DType::F32,
                safetensors::Dtype::BF16 => DType::Bf16,
                safetensors::Dtype::F16 => DType::F16,
                other => {
                    return Err(ckpt_err(
                        &st_path,
                        format!(
                            "tensor {name} has unsupported dtype {other:?} (f32, bf16, f16 only)"
                        ),
                    ))
                }
            };
            let (start, end) = (
                data_start + info.data_offsets.0,
                data_start + info.data_offsets.1,
            );
            if end > map.len() {
                return Err(ckpt_err(
                    &st_path,
                    format!(
                        "truncated: tensor {name} ends at byte {end} of a {}-byte file",
                        map.len()
                    ),
                ));
            }
            let n: usize = info.shape.iter().product();
            if end - start != n * dtype.size() {
                return Err(ckpt_err(
                    &st_path,
                    format!(
                        "tensor {name}: {} bytes for shape {:?}",
                        end - start,
                        info.shape
                    ),
                ));
            }
            // Aliases (FlashVLA's older layouts store one tensor under several names) must
            // agree: one copy is kept.
            if let Some((first, e)) = stored_as.get(&name).zip(entries.get(&name)) {
                let e: &Entry = e;
                if e.dtype != dtype
                    || e.shape != info.shape
                    || map[e.start..e.end] != map[start..end]
                {
                    return Err(ckpt_err(
                        &st_path,
                        format!(
                            "{first} and {stored} both hold {name}, with different values: \
                             re-export the checkpoint from one copy"
                        ),
                    ));
                }
                continue;
            }
            stored_as.insert(name.clone(), stored.clone());
            entries.insert(
                name,
                Entry {
                    dtype,
                    shape: info.shape.clone(),
                    start,
                    end,
                },
            );
        }
        // A tied embedding may be stored only as the LM head.
        if !entries.contains_key("vlm.embed_tokens.weight") {
            if let Some(e) = entries.get("vlm.lm_head.weight") {
                let alias = Entry {
                    dtype: e.dtype,
                    shape: e.shape.clone(),
                    start: e.start,
                    end: e.end,
                };
                entries.insert("vlm.embed_tokens.weight".into(), alias);
            }
        }
        let ck = Checkpoint {
            dir,
            config,
            prompt,
            map,
            entries,
        };
        ck.check_coverage(&st_path)?;
        Ok(ck)
    }

    fn check_coverage(&self, path: &Path) -> Result<()> {
        let want = schema(&self.config);
        let mut problems = Vec::new();
        let missing: Vec<&str> = want
            .iter()
            .filter(|(n, _)| !self.entries.contains_key(n))
            .map(|(n, _)| n.as_str())
            .collect();
        if !missing.is_empty() {
            problems.push(format!("missing tensors: {}", missing.join(", ")));
        }
        let wrong: Vec<String> = want
            .iter()
            .filter_map(|(n, s)| {
                self.entries
                    .get(n)
                    .filter(|e| &e.shape != s)
                    .map(|e| format!("{n} is {:?}, expected {s:?}", e.shape))
            })
            .collect();
        if !wrong.is_empty() {
            problems.push(format!("wrong shapes: {}", wrong.join("; ")));
        }
        let wanted: std::collections::HashSet<&str> =
            want.iter().map(|(n, _)| n.as_str()).collect();
        let mut unexpected: Vec<&str> = self
            .entries
            .keys()
            .map(|s| s.as_str())
            .filter(|n| !wanted.contains(n) && !known_unused(n))
            .collect();
        unexpected.sort();
        if !unexpected.is_empty() {
            problems.push(format!("unexpected tensors: {}", unexpected.join(", ")));
        }
        if problems.is_empty() {
            Ok(())
        } else {
            Err(ckpt_err(path, problems.join(" | ")))
        }
    }

    /// The stored dtype of `name`.
    pub fn dtype(&self, name: &str) -> Result<DType> {
        self.entry(name).map(|e| e.dtype)
    }

    fn entry(&self, name: &str) -> Result<&Entry> {
        self.entries
            .get(name)
            .ok_or_else(|| ckpt_err(&self.dir, format!("missing tensor {name}")))
    }

    /// `name` converted to f32 (exact for every stored dtype).
    pub fn f32(&self, name: &str) -> Result<Vec<f32>> {
        let e = self.entry(name)?;
        let st = match e.dtype {
            DType::F32 => safetensors::Dtype::F32,
            DType::Bf16 => safetensors::Dtype::BF16,
            DType::F16 => safetensors::Dtype::F16,
            DType::U32 => unreachable!("rejected at open"),
        };
        let v = decode_floats(st, &self.map[e.start..e.end]).expect("a float dtype");
        if let Some(i) = v.iter().position(|x| !x.is_finite()) {
            return Err(ckpt_err(
                &self.dir,
                format!("tensor {name} holds a non-finite value at element {i}"),
            ));
        }
        Ok(v)
    }
}

/// Writes a canonical checkpoint: `config.json` and `model.safetensors` with every tensor stored
/// as `dtype` (f32, bf16 or f16).
pub fn write_checkpoint(
    dir: &Path,
    cfg: &PolicyConfig,
    tensors: &BTreeMap<String, (Vec<usize>, Vec<f32>)>,
    dtype: DType,
) -> Result<()> {
    std::fs::create_dir_all(dir)?;
    crate::fsio::write_file(&dir.join("config.json"), (cfg.to_json() + "\n").as_bytes())?;
    let st_dtype = match dtype {
        DType::F32 => safetensors::Dtype::F32,
        DType::Bf16 => safetensors::Dtype::BF16,
        DType::F16 => safetensors::Dtype::F16,
        DType::U32 => return Err(Error::Input("checkpoints hold float tensors".into())),
    };
    let bytes: Vec<(String, Vec<usize>, Vec<u8>)> = tensors
        .iter()
        .map(|(n, (shape, data))| {
            let b: Vec<u8> = match dtype {
                DType::F32 => data.iter().flat_map(|x| x.to_le_bytes()).collect(),
                DType::Bf16 => data
                    .iter()
                    .flat_map(|&x| bf16::from_f32(x).to_le_bytes())
                    .collect(),
                _ => data
                    .iter()
                    .flat_map(|&x| f16::from_f32(x).to_le_bytes())
                    .collect(),
            };
            (n.clone(), shape.clone(), b)
        })
        .collect();
    let views: Vec<(String, safetensors::tensor::TensorView)> = bytes
        .iter()
        .map(|(n, s, b)| {
            Ok((
                n.clone(),
                safetensors::tensor::TensorView::new(st_dtype, s.clone(), b)
                    .map_err(|e| Error::Input(format!("{n}: {e:?}")))?,
            ))
        })
        .collect::<Result<_>>()?;
    let st = safetensors::serialize(views, None).map_err(|e| ckpt_err(dir, format!("{e:?}")))?;
    crate::fsio::write_file(&dir.join("model.safetensors"), &st)
}
