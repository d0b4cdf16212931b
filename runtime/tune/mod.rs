//! Kernels chosen by measurement on the user's device: every candidate variant a kernel family
//! has on this adapter is checked against its CPU twin, then timed at the shapes a policy runs,
//! and the fastest passing one goes into the device's [`Tuning`].
//!
//! - **Candidates** are the values of each [`Dimension`] of a `Tuning`, kept only where the device
//!   can run them (subgroups of one fixed size, GL's lack of read-only storage textures).
//! - **Search**: coordinate descent from the defaults, one dimension at a time, each candidate
//!   timed on that family's cases with the others held, within a time budget. A candidate whose
//!   twin check fails on any case is rejected and never selected; one that is faster replaces
//!   the current choice only by [`SWITCH_MARGIN`], twice.
//! - **When**: `flashvla tune` measures and prints the table; opening a device through
//!   [`crate::Device`] reads the cache and measures on a miss ([`TuneMode`], `FLASHVLA_TUNE`).
//! - **Cache**: [`cache`], a JSON file per device, keyed by the adapter, its driver, the wgpu
//!   and flashvla versions and the shape set.

pub mod cache;

use crate::check::{attention_case, linear_case, norm_case, Case};
use crate::check::{prefix_attention_shape, streaming_attention_shape};
use crate::config::PolicyConfig;
use crate::error::Result;
pub use crate::gpu::TuneMode;
use crate::gpu::{
    AttentionPath, BlockRows, DType, FewRows, Gpu, KvSharing, ManyRows, MidRows, NormVariant,
    SharedTile, Tuning, WeightStorage,
};
use crate::kernels::attention::AttentionShape;
use crate::kernels::linear::{Epilogue, LinearPath, SKINNY_ROWS, SMALL_M_ROWS};
use crate::kernels::norm::{NormKind, WeightMode};
use serde::Serialize;
use std::time::Duration;
use web_time::Instant;

/// The budget a device open measures within on a cache miss (checked between candidates, so one
/// candidate may run past it). A search cut short caches what it chose, marked incomplete;
/// `flashvla tune` measures everything.
pub const DEFAULT_BUDGET: Duration = Duration::from_secs(5);

/// How much faster than the current choice a candidate must be, in its first timing and again
/// when both are timed back to back, to replace it: on a noisy machine a variant that merely
/// ties never displaces the measured defaults.
pub const SWITCH_MARGIN: f64 = 0.05;

/// A linear launch to time: `[m, k] × [n (2n for GLU), k]ᵀ`.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct LinearShape {
    /// Rows of x.
    pub m: usize,
    /// Output columns.
    pub n: usize,
    /// The reduction length.
    pub k: usize,
    /// The weights' storage type.
    #[serde(skip)]
    pub dtype: DType,
    /// The fused epilogue.
    #[serde(skip)]
    pub epilogue: Epilogue,
}

/// A norm launch to time.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct NormShape {
    /// Rows.
    pub m: usize,
    /// Row width.
    pub d: usize,
    /// RMS or layer norm.
    #[serde(skip)]
    pub kind: NormKind,
    /// With an adaRMS/FiLM table lookup.
    pub modulated: bool,
}

/// The shapes candidates are timed at.
#[derive(Clone, Debug, Serialize)]
pub struct ShapeSet {
    /// `generic`, a preset's name or a checkpoint's directory.
    pub name: String,
    /// The linear launches.
    pub linear: Vec<LinearShape>,
    /// The attention launches, named.
    #[serde(skip)]
    pub attention: Vec<(String, AttentionShape)>,
    /// The norm launches.
    pub norm: Vec<NormShape>,
}

impl ShapeSet {
    /// SmolVLA's expert and vision shapes at a streaming tick (N = 4, C = 10), trimmed to what a
    /// software adapter measures in seconds: what a device open measures before any policy is
    /// known.
    pub fn generic() -> ShapeSet {
        let lin = |m, n, k, epilogue| LinearShape {
            m,
            n,
            k,
            dtype: DType::Bf16,
            epilogue,
        };
        ShapeSet {
            name: "generic".into(),
            linear: vec![
                lin(40, 1600, 720, Epilogue::None),
                lin(40, 2048, 720, Epilogue::SwiGlu),
                lin(8, 2048, 720, Epilogue::None),
                lin(128, 768, 768, Epilogue::GeluTanh),
            ],
            attention: vec![
                (
                    "expert-self".into(),
                    streaming_attention_shape(15, 5, 64, 113, 4, 10, true, false),
                ),
                ("vision".into(), prefix_attention_shape(12, 12, 64, 128)),
            ],
            norm: vec![
                NormShape {
                    m: 40,
                    d: 720,
                    kind: NormKind::Rms,
                    modulated: true,
                },
                NormShape {
                    m: 128,
                    d: 768,
                    kind: NormKind::Layer,
                    modulated: false,
                },
            ],
        }
    }

    /// The shapes `cfg` runs: its expert's projections and MLP at a streaming tick (and at the
    /// few rows of one chunk), its VLM's at the prefix, its vision tower's at one camera, and
    /// attention over each; capped in rows so that a software adapter measures in seconds.
    pub fn of_config(name: &str, cfg: &PolicyConfig) -> ShapeSet {
        const MAX_ROWS: usize = 256;
        let e = &cfg.expert;
        let v = &cfg.vlm;
        let tick = (cfg.stream.num_slots * cfg.stream.chunk_size).clamp(1, MAX_ROWS);
        let lin = |m: usize, n, k, epilogue| LinearShape {
            m: m.clamp(1, MAX_ROWS),
            n,
            k,
            dtype: DType::Bf16,
            epilogue,
        };
        let qkv = |s: &crate::config::StackConfig| (s.num_heads + 2 * s.num_kv_heads) * s.head_dim;
        let prefix = 64 + 48;
        let mut linear = vec![
            lin(tick, qkv(e), e.width, Epilogue::None),
            lin(tick, e.mlp_dim, e.width, Epilogue::SwiGlu),
            lin(tick, e.width, e.mlp_dim, Epilogue::Residual),
            lin(
                cfg.stream.chunk_size.min(SMALL_M_ROWS),
                e.mlp_dim,
                e.width,
                Epilogue::None,
            ),
            lin(prefix, qkv(v), v.width, Epilogue::None),
        ];
        let mut attention = vec![(
            "expert".to_string(),
            streaming_attention_shape(
                e.num_heads,
                e.num_kv_heads,
                e.head_dim,
                prefix,
                cfg.stream.num_slots,
                cfg.stream.chunk_size,
                cfg.state_token,
                false,
            ),
        )];
        let mut norm = vec![NormShape {
            m: tick,
            d: e.width,
            kind: NormKind::Rms,
            modulated: true,
        }];
        if let Some(vis) = &cfg.vision {
            let patches = (vis.image_size / vis.patch_size.max(1))
                .pow(2)
                .clamp(1, MAX_ROWS);
            let heads = vis.num_attention_heads.max(1);
            linear.push(lin(
                patches,
                vis.intermediate_size,
                vis.hidden_size,
                Epilogue::GeluTanh,
            ));
            attention.push((
                "vision".into(),
                prefix_attention_shape(heads, heads, vis.hidden_size / heads, patches),
            ));
            norm.push(NormShape {
                m: patches,
                d: vis.hidden_size,
                kind: NormKind::Layer,
                modulated: false,
            });
        }
        ShapeSet {
            name: name.into(),
            linear,
            attention,
            norm,
        }
    }

    /// A stable digest of the shapes, for the cache key.
    pub fn fingerprint(&self) -> String {
        let mut s = String::new();
        for l in &self.linear {
            s += &format!("L{}x{}x{}{:?}{:?};", l.m, l.n, l.k, l.dtype, l.epilogue);
        }
        for (n, a) in &self.attention {
            s += &format!("A{n}{a:?};");
        }
        for n in &self.norm {
            s += &format!("N{}x{}{:?}{};", n.m, n.d, n.kind, n.modulated);
        }
        format!("{:016x}", fnv1a(s.as_bytes()))
    }
}

/// FNV-1a: a digest that stays the same across Rust releases (std's hasher may not).
pub(crate) fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| {
        (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
    })
}

/// One axis of the search: a field of [`Tuning`] and the kernel family whose cases time it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Dimension {
    /// [`Tuning::weights`], timed on the linear cases.
    WeightStorage,
    /// `linear.few_rows`, timed on the cases with M ≤ 8.
    LinearFewRows,
    /// `linear.mid_rows`, timed on the cases with 8 < M ≤ 64 (a tick's rows).
    LinearMidRows,
    /// `linear.many_rows`, timed on the cases with M > 64 (prefill, vision).
    LinearManyRows,
    /// `linear.shared_x`.
    LinearSharedX,
    /// `linear.rows`.
    LinearBlockRows,
    /// `attention.path`.
    AttentionPath,
    /// `attention.kv`.
    AttentionKv,
    /// `norm.variant`.
    NormVariant,
}

impl Dimension {
    /// In search order: storage first (every GEMM depends on it), then each family.
    pub const ALL: [Dimension; 9] = [
        Dimension::WeightStorage,
        Dimension::LinearFewRows,
        Dimension::LinearMidRows,
        Dimension::LinearManyRows,
        Dimension::LinearSharedX,
        Dimension::LinearBlockRows,
        Dimension::AttentionPath,
        Dimension::AttentionKv,
        Dimension::NormVariant,
    ];

    /// `t` with each value of this dimension that `gpu` can run, `t` itself first (a search cut
    /// short by its budget has always measured the current choice).
    pub fn candidates(self, gpu: &Gpu, t: Tuning) -> Vec<Tuning> {
        let c = gpu.caps();
        let fixed_sg = c.subgroup
            && c.subgroup_min_size == c.subgroup_max_size
            && [4, 8, 16].contains(&c.subgroup_min_size);
        let mut out = vec![t];
        let mut with = |f: &dyn Fn(&mut Tuning)| {
            let mut x = t;
            f(&mut x);
            if !out.contains(&x) {
                out.push(x);
            }
        };
        match self {
            Dimension::WeightStorage => {
                with(&|x| x.weights = WeightStorage::Buffer);
                // GL's read-only storage textures are not relied on.
                if gpu.info().backend != wgpu::Backend::Gl {
                    with(&|x| x.weights = WeightStorage::Texture);
                }
            }
            Dimension::LinearFewRows => {
                with(&|x| x.linear.few_rows = FewRows::SmallM);
                with(&|x| x.linear.few_rows = FewRows::Tiled);
            }
            Dimension::LinearMidRows => {
                with(&|x| x.linear.mid_rows = MidRows::Blocked);
                for splits in [1u8, 2, 4] {
                    with(&|x| x.linear.mid_rows = MidRows::Skinny { splits });
                }
            }
            Dimension::LinearManyRows => {
                with(&|x| x.linear.many_rows = ManyRows::Blocked);
                for tile in SharedTile::ALL.into_iter().filter(|t| t.fits(c)) {
                    with(&|x| x.linear.many_rows = ManyRows::Shared(tile));
                }
                if c.coop_f32_8x8 {
                    with(&|x| x.linear.many_rows = ManyRows::Coop);
                }
            }
            Dimension::LinearSharedX => {
                with(&|x| x.linear.shared_x = false);
                if fixed_sg {
                    with(&|x| x.linear.shared_x = true);
                }
            }
            Dimension::LinearBlockRows => {
                for r in [4u8, 8] {
                    with(&|x| x.linear.rows = BlockRows::Fixed(r));
                }
                if t.linear.shared_x && fixed_sg {
                    with(&|x| x.linear.rows = BlockRows::GatherModel);
                }
            }
            Dimension::AttentionPath => {
                with(&|x| x.attention.path = AttentionPath::Fused);
                with(&|x| x.attention.path = AttentionPath::Gemm);
            }
            Dimension::AttentionKv => {
                with(&|x| x.attention.kv = KvSharing::Tiles);
                if fixed_sg && t.attention.path == AttentionPath::Fused {
                    with(&|x| x.attention.kv = KvSharing::Shuffle);
                }
            }
            Dimension::NormVariant => {
                with(&|x| x.norm.variant = NormVariant::WorkgroupTree);
                if fixed_sg {
                    with(&|x| x.norm.variant = NormVariant::SubgroupRow);
                }
            }
        }
        out
    }

    /// The cases that time this dimension at `shapes`.
    fn cases(self, gpu: &Gpu, shapes: &ShapeSet) -> Vec<Result<Case>> {
        let linear = |rows: std::ops::RangeInclusive<usize>| -> Vec<Result<Case>> {
            shapes
                .linear
                .iter()
                .filter(|l| rows.contains(&l.m))
                .enumerate()
                .map(|(i, l)| {
                    let seed = 100 + i as u64;
                    linear_case(
                        gpu,
                        l.m,
                        l.n,
                        l.k,
                        l.dtype,
                        l.epilogue,
                        LinearPath::Auto,
                        seed,
                    )
                })
                .collect()
        };
        match self {
            Dimension::WeightStorage | Dimension::LinearSharedX | Dimension::LinearBlockRows => {
                linear(1..=usize::MAX)
            }
            Dimension::LinearFewRows => linear(1..=SMALL_M_ROWS),
            Dimension::LinearMidRows => linear(SMALL_M_ROWS + 1..=SKINNY_ROWS),
            Dimension::LinearManyRows => linear(SKINNY_ROWS + 1..=usize::MAX),
            Dimension::AttentionPath | Dimension::AttentionKv => shapes
                .attention
                .iter()
                .enumerate()
                .map(|(i, (n, a))| attention_case(gpu, n, *a, 200 + i as u64))
                .collect(),
            Dimension::NormVariant => shapes
                .norm
                .iter()
                .enumerate()
                .map(|(i, n)| {
                    let wm = match n.kind {
                        NormKind::Layer => WeightMode::Plain,
                        NormKind::Rms => WeightMode::Plain,
                    };
                    norm_case(gpu, n.m, n.d, n.kind, wm, n.modulated, 300 + i as u64)
                })
                .collect(),
        }
    }
}

/// One measured candidate.
#[derive(Clone, Debug, Serialize)]
pub struct Trial {
    /// What was varied.
    pub dimension: Dimension,
    /// The candidate's description ([`Tuning::describe`] of the field).
    pub candidate: String,
    /// Median time over the dimension's cases, summed (ms); `None` when rejected.
    pub ms: Option<f64>,
    /// Why it was rejected: a twin mismatch, or a launch that could not be built.
    pub rejected: Option<String>,
    /// For the fastest challenger of a current choice it beat by [`SWITCH_MARGIN`]: both timed
    /// once more back to back, (this candidate, the current choice), ms.
    pub confirm_ms: Option<(f64, f64)>,
    /// Whether it was kept.
    pub chosen: bool,
}

/// What [`measure`] found.
#[derive(Clone, Debug, Serialize)]
pub struct Report {
    /// The shape set's name.
    pub shape_set: String,
    /// The chosen tuning (before the device's knobs).
    pub tuning: Tuning,
    /// Every candidate measured, in order.
    pub trials: Vec<Trial>,
    /// Every dimension was measured within the budget.
    pub complete: bool,
    /// How long the search took.
    pub seconds: f64,
}

impl Report {
    /// The table `flashvla tune` prints.
    pub fn markdown(&self) -> String {
        let mut s = String::from("| family | candidate | ms (sum of medians) | result |\n");
        s += "|---|---|---:|---|\n";
        for t in &self.trials {
            s += &format!(
                "| {} | {} | {} | {} |\n",
                serde_json::to_value(t.dimension)
                    .ok()
                    .and_then(|v| v.as_str().map(str::to_string))
                    .unwrap_or_default(),
                t.candidate,
                t.ms.map_or("—".into(), |m| format!("{m:.3}")),
                match (&t.rejected, t.chosen) {
                    (Some(why), _) => format!("rejected: {why}"),
                    (None, true) => "**chosen**".into(),
                    (None, false) => String::new(),
                } + &t.confirm_ms.map_or(String::new(), |(new, old)| {
                    format!(" (timed again: {new:.3} vs the current choice's {old:.3})")
                })
            );
        }
        s
    }
}

/// What the search calls a twin check, so a test can make a candidate fail it.
pub type TwinCheck<'a> = &'a dyn Fn(&Gpu, &Tuning, &Case) -> Result<bool>;

/// The twin check every candidate passes before it is timed.
pub fn verify_against_twin(gpu: &Gpu, _t: &Tuning, case: &Case) -> Result<bool> {
    Ok(case.verify(gpu)?.pass)
}

/// Measures every candidate `gpu` can run at `shapes`, starting from its current tuning, within
/// `budget`; leaves the chosen tuning set on `gpu` and returns the report. `progress` gets
/// (trials done, an upper bound on trials).
pub fn measure(
    gpu: &Gpu,
    shapes: &ShapeSet,
    budget: Duration,
    check: TwinCheck,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<Report> {
    let start = Instant::now();
    let mut best = gpu.tuning();
    let mut trials = Vec::new();
    let bound = Dimension::ALL.len() * 4;
    let mut complete = true;
    'search: for dim in Dimension::ALL {
        let mut times: Vec<(Tuning, f64)> = Vec::new();
        let first = trials.len();
        for cand in dim.candidates(gpu, best) {
            if start.elapsed() > budget {
                complete = false;
                // A dimension cut short still chooses among what it measured, which includes
                // the current choice (measured first).
                if times.is_empty() {
                    break 'search;
                }
                break;
            }
            gpu.set_tuning(cand);
            let r = time_candidate(gpu, dim, shapes, &cand, check);
            let (ms, rejected) = match r {
                Ok(ms) => (Some(ms), None),
                Err(why) => (None, Some(why)),
            };
            if let Some(ms) = ms {
                times.push((cand, ms));
            }
            trials.push(Trial {
                dimension: dim,
                candidate: describe_field(dim, &cand),
                ms,
                rejected,
                confirm_ms: None,
                chosen: false,
            });
            progress(trials.len(), bound.max(trials.len()));
        }
        // The fastest passing candidate replaces the current choice (measured first) only when
        // it is faster by SWITCH_MARGIN, and again when both are timed once more back to back;
        // where every one failed, the current choice stays.
        let incumbent = times.first().filter(|(t, _)| *t == best).copied();
        if let Some(&(fastest, ms)) = times
            .iter()
            .min_by(|a, b| a.1.partial_cmp(&b.1).unwrap_or(std::cmp::Ordering::Equal))
        {
            best = match incumbent {
                Some((cur, cur_ms)) if fastest != cur => {
                    let beats = |new: f64, old: f64| new < old * (1.0 - SWITCH_MARGIN);
                    let again = |t: Tuning| {
                        gpu.set_tuning(t);
                        time_candidate(gpu, dim, shapes, &t, check).ok()
                    };
                    let confirmed = beats(ms, cur_ms)
                        && match (again(fastest), again(cur)) {
                            (Some(new), Some(old)) => {
                                if let Some(tr) = trials[first..]
                                    .iter_mut()
                                    .find(|tr| tr.candidate == describe_field(dim, &fastest))
                                {
                                    tr.confirm_ms = Some((new, old));
                                }
                                beats(new, old)
                            }
                            _ => false,
                        };
                    if confirmed {
                        fastest
                    } else {
                        cur
                    }
                }
                _ => fastest,
            };
        }
        for tr in &mut trials[first..] {
            tr.chosen = tr.rejected.is_none() && tr.candidate == describe_field(dim, &best);
        }
        if !complete {
            break;
        }
    }
    gpu.set_tuning(best);
    Ok(Report {
        shape_set: shapes.name.clone(),
        tuning: best,
        trials,
        complete,
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// The summed median time of `dim`'s cases under `cand` (set on `gpu`), or why it was rejected.
fn time_candidate(
    gpu: &Gpu,
    dim: Dimension,
    shapes: &ShapeSet,
    cand: &Tuning,
    check: TwinCheck,
) -> std::result::Result<f64, String> {
    let mut total = 0.0;
    for case in dim.cases(gpu, shapes) {
        let case = case.map_err(|e| format!("launch: {e}"))?;
        match check(gpu, cand, &case) {
            Ok(true) => {}
            Ok(false) => {
                return Err(format!(
                    "{} {}: differs from its CPU twin",
                    case.kernel, case.shape
                ))
            }
            Err(e) => return Err(format!("{} {}: {e}", case.kernel, case.shape)),
        }
        let refs = case.refs();
        let mut v = Vec::with_capacity(3);
        for _ in 0..3 {
            v.push(gpu.time(&refs, 2).map_err(|e| e.to_string())?.as_secs_f64() * 1e3 / 2.0);
        }
        v.sort_by(|a, b| a.partial_cmp(b).unwrap_or(std::cmp::Ordering::Equal));
        total += v[1];
    }
    Ok(total)
}

/// The part of `t` that `dim` chooses, as text.
fn describe_field(dim: Dimension, t: &Tuning) -> String {
    match dim {
        Dimension::WeightStorage => t.weights.name().into(),
        Dimension::LinearFewRows => format!("{:?}", t.linear.few_rows),
        Dimension::LinearMidRows => t.linear.mid_rows.name(),
        Dimension::LinearManyRows => t.linear.many_rows.name(),
        Dimension::LinearSharedX => format!("shared x {}", t.linear.shared_x),
        Dimension::LinearBlockRows => match t.linear.rows {
            BlockRows::Fixed(r) => format!("{r} rows"),
            BlockRows::GatherModel => "gather model".into(),
        },
        Dimension::AttentionPath => format!("{:?}", t.attention.path),
        Dimension::AttentionKv => format!("{:?}", t.attention.kv),
        Dimension::NormVariant => format!("{:?}", t.norm.variant),
    }
}

/// Where a device's tuning came from.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Source {
    /// [`Tuning::defaults`] (FLASHVLA_TUNE=off, or nothing to measure with).
    Defaults,
    /// The cache file.
    Cache(String),
    /// Measured now (and cached).
    Measured,
}

/// What opening a device does with its tuning under `mode`: the cache's entry for the generic
/// shape set, else a measurement within [`DEFAULT_BUDGET`] that is then cached. The `FLASHVLA_*`
/// knobs the device was opened with stay applied on top. Failures to read or write the cache
/// are warnings: a device always opens.
pub fn prepare(gpu: &Gpu, mode: TuneMode) -> Result<Source> {
    prepare_with(
        gpu,
        mode,
        cache::cache_dir().as_deref(),
        &ShapeSet::generic(),
        DEFAULT_BUDGET,
    )
}

/// [`prepare`] with the cache in `dir` (`None`: no cache), measuring at `shapes` within `budget`.
pub fn prepare_with(
    gpu: &Gpu,
    mode: TuneMode,
    dir: Option<&std::path::Path>,
    shapes: &ShapeSet,
    budget: Duration,
) -> Result<Source> {
    if mode == TuneMode::Off {
        return Ok(Source::Defaults);
    }
    let key = cache::CacheKey::of(gpu, &shapes.fingerprint());
    let path = dir.map(|d| cache::path_in(d, &key));
    if mode == TuneMode::Cached {
        if let Some(p) = &path {
            // Whatever shapes it was measured at: `flashvla tune --model` tunes for a policy.
            match cache::load(p, &key, None) {
                Ok(entry) => {
                    gpu.set_tuning(gpu.knobs_over(entry.tuning));
                    return Ok(Source::Cache(p.display().to_string()));
                }
                Err(cache::Miss::Absent) => {}
                Err(cache::Miss::Corrupt(why)) => {
                    tracing::warn!("ignoring the tuning cache {} ({why})", p.display())
                }
                Err(cache::Miss::Stale(why)) => {
                    tracing::warn!("ignoring the stale tuning cache {} ({why})", p.display())
                }
            }
        }
    }
    tracing::info!(
        "measuring kernel variants on {} (once per device; FLASHVLA_TUNE=off skips it)",
        gpu.info().name
    );
    let report = measure(gpu, shapes, budget, &verify_against_twin, &mut |_, _| {})?;
    gpu.set_tuning(gpu.knobs_over(report.tuning));
    if let Some(p) = &path {
        let entry = cache::CacheEntry {
            key,
            shape_set: shapes.name.clone(),
            tuning: report.tuning,
            complete: report.complete,
        };
        if let Err(e) = cache::store(p, &entry) {
            tracing::warn!("{e}");
        }
    }
    Ok(Source::Measured)
}
