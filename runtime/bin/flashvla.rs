//! The `flashvla` command line: `info` (adapters), `check` (kernels vs CPU twins).

use clap::{Parser, Subcommand};
use flashvla::check::run_checks;
use flashvla::gpu::{wanted_features, AdapterReport};
use flashvla::{Gpu, GpuOptions};
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "flashvla",
    version,
    about = "Streaming flow-matching VLA policies on any GPU wgpu reaches"
)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Subcommand)]
enum Command {
    /// List every adapter with its backend, type, driver, features and the limits that matter.
    Info,
    /// Run every kernel on the chosen adapter against its CPU twin; non-zero exit on any failure.
    Check,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command.unwrap_or(Command::Check) {
        Command::Info => info(),
        Command::Check => check(),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("flashvla: {e}");
            ExitCode::FAILURE
        }
    }
}

fn print_adapter(i: usize, a: &AdapterReport) {
    let l = &a.limits;
    println!("[{i}] {}", a.info.name);
    println!(
        "    backend {:?}, type {:?}, driver {} ({})",
        a.info.backend, a.info.device_type, a.info.driver, a.info.driver_info
    );
    let named = [
        (wgpu::Features::SHADER_F16, "SHADER_F16"),
        (wgpu::Features::SUBGROUP, "SUBGROUP"),
        (wgpu::Features::TIMESTAMP_QUERY, "TIMESTAMP_QUERY"),
    ];
    debug_assert_eq!(
        named
            .iter()
            .fold(wgpu::Features::empty(), |a, (f, _)| a | *f),
        wanted_features()
    );
    let used: Vec<String> = named
        .iter()
        .map(|(f, name)| format!("{}{name}", if a.features.contains(*f) { "+" } else { "-" }))
        .collect();
    println!("    features used by flashvla: {}", used.join(" "));
    println!(
        "    subgroup size {}..{}",
        a.info.subgroup_min_size, a.info.subgroup_max_size
    );
    println!(
        "    max storage binding {} MiB, max buffer {} MiB, workgroup storage {} KiB, invocations/workgroup {}, workgroups/dim {}",
        l.max_storage_buffer_binding_size >> 20,
        l.max_buffer_size >> 20,
        l.max_compute_workgroup_storage_size >> 10,
        l.max_compute_invocations_per_workgroup,
        l.max_compute_workgroups_per_dimension
    );
}

fn info() -> flashvla::Result<ExitCode> {
    let opts = GpuOptions::from_env();
    let adapters = Gpu::list_adapters(&opts)?;
    if adapters.is_empty() {
        println!(
            "no adapters found; on a machine without a GPU: apt-get install mesa-vulkan-drivers"
        );
        return Ok(ExitCode::FAILURE);
    }
    for (i, a) in adapters.iter().enumerate() {
        print_adapter(i, a);
    }
    let gpu = Gpu::new(&opts)?;
    println!("\nselected: {} (FLASHVLA_ADAPTER=<substring>, FLASHVLA_BACKEND=vulkan|metal|dx12|gl to choose)", gpu.describe());
    let c = &gpu.caps;
    println!(
        "granted: f16 {}, subgroup {}, timestamps {}, max storage binding {} MiB",
        c.f16,
        c.subgroup,
        c.timestamp,
        c.max_storage_binding >> 20
    );
    Ok(ExitCode::SUCCESS)
}

fn check() -> flashvla::Result<ExitCode> {
    let gpu = Gpu::from_env()?;
    println!("adapter: {}", gpu.describe());
    println!(
        "{:<36} {:<38} {:>12} {:>12}  result",
        "kernel", "shape", "max abs err", "max rel err"
    );
    let rows = run_checks(&gpu);
    let mut failed = 0;
    for r in &rows {
        let verdict = if r.pass { "pass" } else { "FAIL" };
        failed += usize::from(!r.pass);
        match &r.error {
            Some(e) => println!(
                "{:<36} {:<38} {:>12} {:>12}  FAIL: {e}",
                r.kernel, r.shape, "-", "-"
            ),
            None => println!(
                "{:<36} {:<38} {:>12.3e} {:>12.3e}  {verdict}",
                r.kernel, r.shape, r.max_abs, r.max_rel
            ),
        }
    }
    println!("{} passed, {} failed", rows.len() - failed, failed);
    Ok(if failed == 0 {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}
