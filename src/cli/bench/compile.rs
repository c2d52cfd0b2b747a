//! `dtp bench compile`: how long the driver takes to compile each kernel's
//! pipeline, and how much resident memory that leaves behind. This is what
//! a cold start pays (no shader cache), and where a driver's compiler
//! chokes on a kernel (SwiftShader on the unrolled convolutions).

use std::time::Instant;

use serde::Serialize;

use super::emit;
use crate::engine::{Gpu, Kernel};
use crate::error::{Error, Result};
use crate::ops;

#[derive(clap::Args, Debug)]
pub struct CompileArgs {
    /// Only these kernels (entry-point names, e.g. conv2d_blocked_wide);
    /// every kernel without it.
    #[arg(long, value_delimiter = ',')]
    pub kernels: Vec<String>,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
pub struct CompileRow {
    pub kernel: &'static str,
    pub shader: &'static str,
    pub seconds: f64,
    /// Growth of this process's resident memory while compiling it (MB);
    /// absent where /proc is not there.
    pub rss_growth_mb: Option<f64>,
}

#[derive(Serialize)]
pub struct CompileReport {
    pub adapter: String,
    pub rows: Vec<CompileRow>,
    pub total_seconds: f64,
    pub peak_rss_mb: Option<f64>,
}

/// Resident memory of this process in MB, from /proc/self/status.
fn resident_mb() -> Option<f64> {
    status_mb("VmRSS:")
}

/// Peak resident memory of this process in MB (VmHWM).
fn peak_resident_mb() -> Option<f64> {
    status_mb("VmHWM:")
}

/// The kB figure of /proc/self/status's line `key`, in MB.
fn status_mb(key: &str) -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with(key))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

fn chosen(names: &[String]) -> Result<Vec<Kernel>> {
    let all = ops::all_kernels();
    if names.is_empty() {
        return Ok(all);
    }
    names
        .iter()
        .map(|n| {
            all.iter().copied().find(|k| k.entry == n).ok_or_else(|| {
                let all: Vec<&str> = all.iter().map(|k| k.entry).collect();
                Error::Invalid(format!(
                    "--kernels: no kernel `{n}`; kernels: {}",
                    all.join(", ")
                ))
            })
        })
        .collect()
}

pub fn run(args: CompileArgs, gpu: &Gpu) -> Result<()> {
    let kernels = chosen(&args.kernels)?;
    let mut rows = Vec::new();
    let start = Instant::now();
    // Rows print as they are measured: a compiler that runs out of memory
    // still leaves the kernels before it on the screen.
    if !args.json {
        println!("adapter: {}", gpu.adapter_name());
        println!(
            "{:<28} {:<22} {:>9} {:>12}",
            "kernel", "shader", "seconds", "RSS +MB"
        );
    }
    for k in kernels {
        let before = resident_mb();
        let t = gpu.prepare(&[k]).as_secs_f64();
        gpu.check_errors()
            .map_err(|e| Error::Gpu(format!("compiling {}: {e}", k.entry)))?;
        let row = CompileRow {
            kernel: k.entry,
            shader: k.shader.file,
            seconds: t,
            rss_growth_mb: before.zip(resident_mb()).map(|(b, a)| a - b),
        };
        if !args.json {
            let rss = row
                .rss_growth_mb
                .map_or("-".to_string(), |m| format!("{m:.1}"));
            println!(
                "{:<28} {:<22} {:>9.3} {:>12}",
                row.kernel, row.shader, row.seconds, rss
            );
        }
        rows.push(row);
    }
    let report = CompileReport {
        adapter: gpu.adapter_name(),
        rows,
        total_seconds: start.elapsed().as_secs_f64(),
        peak_rss_mb: peak_resident_mb(),
    };
    emit(args.json, &report, |r| {
        let peak = r
            .peak_rss_mb
            .map_or("-".to_string(), |m| format!("{m:.0} MB"));
        println!(
            "{} pipelines in {:.2} s; peak resident {peak}",
            r.rows.len(),
            r.total_seconds
        );
    })
}
