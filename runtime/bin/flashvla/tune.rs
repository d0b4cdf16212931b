//! `flashvla tune`: measure every kernel variant the adapter can run at a policy's shapes, keep
//! the fastest that passes its CPU-twin check, cache it, and print the table.

use crate::ui;
use flashvla::tune::{self, cache, ShapeSet};
use flashvla::{Gpu, GpuOptions};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

#[derive(clap::Args)]
pub struct TuneArgs {
    /// Tune at this checkpoint's shapes.
    #[arg(long, conflicts_with = "preset")]
    model: Option<PathBuf>,
    /// Tune at a bench preset's shapes (smolvla-expert, pi05-expert, smolvla-full, pi05-full).
    #[arg(long)]
    preset: Option<String>,
    /// Stop measuring after this many seconds (what is left keeps its defaults).
    #[arg(long, default_value_t = 60.0, value_parser = crate::args::seconds_f64)]
    budget_s: f64,
    /// Print the report as JSON.
    #[arg(long)]
    json: bool,
    /// Measure and print, but leave the cache as it is.
    #[arg(long)]
    no_cache: bool,
}

pub fn tune(a: TuneArgs) -> flashvla::Result<ExitCode> {
    // From the defaults (and any FLASHVLA_* knobs), never from a cached tuning.
    let gpu = Gpu::new(&GpuOptions::from_env()?)?;
    let shapes = match (&a.model, &a.preset) {
        (Some(dir), _) => {
            let ck = flashvla::weights::Checkpoint::open(dir)?;
            ShapeSet::of_config(&dir.display().to_string(), &ck.config)
        }
        (None, Some(p)) => match flashvla::bench::preset(p) {
            Some(cfg) => ShapeSet::of_config(p, &cfg),
            None => {
                return Err(flashvla::Error::Input(format!(
                    "unknown preset {p:?}; presets: {}",
                    flashvla::bench::presets().join(", ")
                )))
            }
        },
        (None, None) => ShapeSet::generic(),
    };
    let bar = ui::bar(0, "measuring kernel variants");
    let report = tune::measure(
        &gpu,
        &shapes,
        Duration::from_secs_f64(a.budget_s),
        &tune::verify_against_twin,
        &mut |done, total| {
            bar.set_length(total as u64);
            bar.set_position(done as u64);
        },
    );
    bar.finish_and_clear();
    let report = report?;
    let mut cached = None;
    if !a.no_cache {
        if let Some(dir) = cache::cache_dir() {
            let key = cache::CacheKey::of(&gpu, &shapes.fingerprint());
            let path = cache::path_in(&dir, &key);
            cache::store(
                &path,
                &cache::CacheEntry {
                    key,
                    shape_set: shapes.name.clone(),
                    tuning: report.tuning,
                    complete: report.complete,
                },
            )?;
            cached = Some(path);
        }
    }
    if a.json {
        println!(
            "{}",
            serde_json::json!({
                "adapter": gpu.describe(),
                "shapes": shapes,
                "report": report,
                "cache": cached.as_ref().map(|p| p.display().to_string()),
            })
        );
    } else {
        println!("adapter: {}", gpu.describe());
        println!(
            "shape set: {} ({} linear, {} attention, {} norm launches)",
            shapes.name,
            shapes.linear.len(),
            shapes.attention.len(),
            shapes.norm.len()
        );
        print!("{}", report.markdown());
        println!(
            "chosen in {:.1} s{}: {}",
            report.seconds,
            if report.complete {
                ""
            } else {
                " (budget spent: the rest keeps its defaults)"
            },
            report.tuning.describe()
        );
        match &cached {
            Some(p) => println!("cached in {} (FLASHVLA_TUNE=off ignores it)", p.display()),
            None => println!("not cached"),
        }
    }
    Ok(ExitCode::SUCCESS)
}
