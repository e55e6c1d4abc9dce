//! `vpdd`: the command line. It parses, then calls the pipeline's crates.

mod baseline;
mod bench;
mod bench_models;
mod bench_text;
mod collect;
mod commands;
mod compare;
mod embed;
mod ingest;
mod lerobot;
mod placements;
mod scale;
mod serve;
mod stages;
mod vqvae;

use clap::Parser;

fn main() {
    tune_allocator();
    // A write past a file-size limit (`ulimit -f`) must be an error that names
    // the file, like a full disk, not a signal that kills the process mid-stage.
    // SAFETY: setting a signal's disposition to ignore, before any thread starts.
    unsafe {
        libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
    }
    let cli = commands::Cli::parse();
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_env("VPDD_LOG").unwrap_or_else(|_| "info".into()))
        .with_writer(std::io::stderr)
        .with_target(false)
        .init();
    if let Err(e) = commands::run(cli) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

/// Page faults are very expensive on small VMs: with glibc's default
/// thresholds every large tensor is a fresh mmap, and one training step ran
/// 13× slower (docs/ARCHITECTURE.md, "The allocator"). Keep freed memory in the heap instead.
fn tune_allocator() {
    // SAFETY: mallopt only adjusts allocator parameters; called before any thread starts.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
    }
}
