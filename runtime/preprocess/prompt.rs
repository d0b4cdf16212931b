//! Task text → prompt token ids, as each family's LeRobot preprocessor builds them.
//!
//! - SmolVLA: the task with `"\n"` appended (`smolvla_new_line_processor`), tokenised with the
//!   SmolVLM2 tokenizer, truncated to `tokenizer_max_length` (48); batch 1 pads nothing.
//! - π0.5: `Task: <task, stripped, "_" and "\n" → " ">, State: <bins>;\nAction: `, where the bins
//!   are the *normalised* state discretised into 256 bins over [−1, 1] (`np.digitize` against the
//!   left edges, minus one), tokenised with the PaliGemma tokenizer (BOS added), max length 200.
//!   LeRobot pads to 200; flashvla drops the padding, which is exact because positions skip pads.
//!
//! The tokenizer is an HF `tokenizer.json`, read by the `tokenizers` crate. Where it is looked for:
//! the `--tokenizer` path, the checkpoint directory, then the directory inside the checkpoint
//! that `vlm_model_name` (or the preprocessor's `tokenizer_name`) names ([`find_tokenizer`]).

use crate::error::{Error, Result};
use std::path::{Path, PathBuf};

/// SmolVLA's prompt text.
pub fn smolvla_prompt(task: &str) -> String {
    format!("{task}\n")
}

/// The 256-bin index LeRobot/openpi give a normalised state value: the number of left edges
/// `linspace(−1, 1, 257)[:-1]` at or below it, minus one (so −1 below the range, 255 at the top).
pub fn state_bin(x: f32) -> i32 {
    let x = x as f64;
    // Edge k is −1 + 2k/256; count the k in 0..256 with edge ≤ x (np.digitize, right=False).
    let edges_le = (0..256)
        .take_while(|&k| -1.0 + 2.0 * k as f64 / 256.0 <= x)
        .count();
    edges_le as i32 - 1
}

/// π0.5's prompt text for a task and a normalised state.
pub fn pi05_prompt(task: &str, normalized_state: &[f32]) -> String {
    let cleaned = task.trim().replace(['_', '\n'], " ");
    let bins: Vec<String> = normalized_state
        .iter()
        .map(|&x| state_bin(x).to_string())
        .collect();
    format!("Task: {cleaned}, State: {};\nAction: ", bins.join(" "))
}

/// How a family turns a task (and, for π0.5, the state) into prompt text.
#[derive(Clone, Debug, PartialEq)]
pub enum PromptFormat {
    /// `task + "\n"`.
    Smolvla,
    /// `"<bos>" + task + "\n"`.
    Lingbot,
    /// `Task: …, State: <bins>;\nAction: `, from the raw state normalised with these statistics.
    Pi05 {
        /// The raw state's length.
        state_dim: usize,
        /// The state normalisation the bins are computed after.
        state_norm: Box<crate::config::NormStats>,
    },
}

impl PromptFormat {
    /// The format of `cfg`'s family.
    pub fn of(cfg: &crate::config::PolicyConfig) -> PromptFormat {
        use crate::families::PromptStyle;
        match crate::families::of(cfg.family).prompt_style() {
            PromptStyle::TaskLine => PromptFormat::Smolvla,
            PromptStyle::BosTaskLine => PromptFormat::Lingbot,
            PromptStyle::TaskAndStateBins => PromptFormat::Pi05 {
                state_dim: cfg.state_dim,
                state_norm: Box::new(cfg.state_norm.clone()),
            },
        }
    }

    /// The prompt text LeRobot's preprocessor builds from a task and the *raw* state.
    pub fn text(&self, task: &str, raw_state: &[f32]) -> Result<String> {
        match self {
            PromptFormat::Smolvla => Ok(smolvla_prompt(task)),
            // LingBot's `prepare_language`: the literal "<bos>", no chat template.
            PromptFormat::Lingbot => Ok(format!("<bos>{task}\n")),
            PromptFormat::Pi05 {
                state_dim,
                state_norm,
            } => {
                crate::model::check_state(*state_dim, raw_state)?;
                let z: Vec<f32> = raw_state
                    .iter()
                    .enumerate()
                    .map(|(i, &x)| state_norm.normalize(i, x))
                    .collect();
                Ok(pi05_prompt(task, &z))
            }
        }
    }
}

/// A loaded `tokenizer.json` with the family's length limit.
#[derive(Clone)]
pub struct PromptTokenizer {
    tokenizer: tokenizers::Tokenizer,
    /// Where it was read from.
    pub path: PathBuf,
    /// Longest prompt in tokens (LeRobot's `tokenizer_max_length`).
    pub max_length: usize,
}

impl std::fmt::Debug for PromptTokenizer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "PromptTokenizer({}, max {})",
            self.path.display(),
            self.max_length
        )
    }
}

impl PromptTokenizer {
    /// Loads `tokenizer.json` at `path`, truncating prompts to `max_length` tokens.
    pub fn load(path: &Path, max_length: usize) -> Result<PromptTokenizer> {
        let bad = |e: &dyn std::fmt::Display| Error::Checkpoint {
            path: path.display().to_string(),
            message: format!("not a usable tokenizer.json: {e}"),
        };
        let bytes = crate::fsio::read(path, crate::fsio::Kind::Tokenizer)?;
        let mut tokenizer = tokenizers::Tokenizer::from_bytes(bytes).map_err(|e| bad(&e))?;
        if max_length == 0 {
            return Err(Error::Config(
                "tokenizer_max_length must be positive".into(),
            ));
        }
        // Truncate as HF does (`truncation=True`): the text is cut, the special tokens the
        // post-processor adds are kept. No padding: flashvla drops LeRobot's pads anyway.
        tokenizer
            .with_truncation(Some(tokenizers::TruncationParams {
                max_length,
                ..Default::default()
            }))
            .map_err(|e| bad(&e))?;
        tokenizer.with_padding(None);
        Ok(PromptTokenizer {
            tokenizer,
            path: path.to_path_buf(),
            max_length,
        })
    }

    /// Token ids of `text`, special tokens added as the tokenizer's post-processor says (BOS for
    /// PaliGemma), truncated to `max_length` like LeRobot's `truncation=True`.
    pub fn encode(&self, text: &str) -> Result<Vec<u32>> {
        let enc = self
            .tokenizer
            .encode(text, true)
            .map_err(|e| Error::Input(format!("cannot tokenise the prompt: {e}")))?;
        let ids = enc.get_ids().to_vec();
        if ids.is_empty() {
            return Err(Error::Input("the prompt tokenises to nothing".into()));
        }
        Ok(ids)
    }

    /// Vocabulary size, special tokens included.
    pub fn vocab_size(&self) -> usize {
        self.tokenizer.get_vocab_size(true)
    }
}

/// Where the tokenizer for a checkpoint is: `explicit` (a file or a directory holding
/// `tokenizer.json`), else `<checkpoint>/tokenizer.json`, else `<vlm_model_name>/tokenizer.json`
/// when that names a local directory. Those two must lie inside the checkpoint (links included):
/// a checkpoint does not get to name files elsewhere; `explicit` may. The error says where to
/// put one.
pub fn find_tokenizer(
    checkpoint: &Path,
    vlm_model_name: Option<&str>,
    explicit: Option<&Path>,
) -> Result<PathBuf> {
    let in_dir = |p: &Path| {
        if p.is_dir() {
            p.join("tokenizer.json")
        } else {
            p.to_path_buf()
        }
    };
    if let Some(p) = explicit {
        let f = in_dir(p);
        return if f.exists() {
            Ok(f)
        } else {
            Err(Error::Input(format!(
                "--tokenizer {}: no tokenizer.json there",
                p.display()
            )))
        };
    }
    let mut tried = vec![checkpoint.join("tokenizer.json")];
    if let Some(name) = vlm_model_name {
        tried.push(Path::new(name).join("tokenizer.json"));
    }
    for f in &tried {
        // `exists`, not `is_file`: a FIFO or device there is refused by the read, not skipped.
        if f.exists() && crate::fsio::within(checkpoint, f) {
            return Ok(f.clone());
        }
    }
    Err(Error::Input(format!(
        "no tokenizer found (looked at {}). The hub is not reachable from flashvla: copy the \
         model's tokenizer.json{} into the checkpoint directory, or pass --tokenizer DIR",
        tried
            .iter()
            .map(|p| p.display().to_string())
            .collect::<Vec<_>>()
            .join(", "),
        vlm_model_name
            .map(|n| format!(" (from {n})"))
            .unwrap_or_default()
    )))
}
