//! The few-demos grid's results: Markdown tables and the success plot.

use super::{CellResult, ExperimentResults, Variant};
use anyhow::Result;
use std::path::Path;
use vpdd_policy::eval::wilson95;

pub(super) fn percent(k: u32, n: u32) -> String {
    let [lo, hi] = wilson95(k, n);
    format!("{:.0} % ({:.0}–{:.0})", 100.0 * k as f64 / n.max(1) as f64, 100.0 * lo, 100.0 * hi)
}

/// The results as Markdown: mean success per cell (Wilson 95 %), then per task.
pub fn markdown(r: &ExperimentResults) -> String {
    let cell = |v: Variant, n: u32| r.cells.iter().find(|c| c.variant == v.name() && c.demos_per_task == n);
    let mut md = format!(
        "# Experiment: few demos (config hash `{}`)\n\nMean success over {} episodes per task on {}, Wilson 95 % intervals.\n\n",
        r.config_hash,
        r.spec.episodes_per_task,
        r.tasks.join(", ")
    );
    // columns by demos per task, whatever order the grid was run in
    let mut demos = r.spec.demos.clone();
    demos.sort_unstable();
    demos.dedup();
    md += "| p_θ1 |";
    for n in &demos {
        md += &format!(" {n} demo{} / task |", if *n == 1 { "" } else { "s" });
    }
    md += "\n|---|";
    md += &"---:|".repeat(demos.len());
    md += "\n";
    for &v in &r.spec.variants {
        md += &format!("| {} |", v.describe());
        for &n in &demos {
            md += &match cell(v, n) {
                Some(c) => format!(" {} |", percent(c.eval.mean.successes, c.eval.mean.episodes)),
                None => " — |".into(),
            };
        }
        md += "\n";
    }
    md += "\n## Per task\n\n| p_θ1 | demos / task |";
    for t in &r.tasks {
        md += &format!(" {t} |");
    }
    md += " offline action error | predicted future vs copying the history | CPU min |\n|---|---:|";
    md += &"---:|".repeat(r.tasks.len() + 3);
    md += "\n";
    for c in &r.cells {
        md += &format!("| {} | {} |", c.variant, c.demos_per_task);
        for t in &r.tasks {
            md += &match c.eval.tasks.iter().find(|x| &x.task == t) {
                Some(x) => format!(" {}/{} |", x.successes, x.episodes),
                None => " — |".into(),
            };
        }
        let mut db = match (c.psnr_predicted, c.psnr_copy_history) {
            (Some(p), Some(h)) => format!("{p:.2} vs {h:.2} dB"),
            _ => "—".into(),
        };
        if let (Some(p), Some(h)) = (c.ssim_predicted, c.ssim_copy_history) {
            db += &format!(", SSIM {p:.3} vs {h:.3}");
        }
        if let (Some(p), Some(h)) = (c.fvd_predicted, c.fvd_copy_history) {
            db += &format!(", FVD {p:.1} vs {h:.1}");
        }
        if let (Some(p), Some(h)) = (c.token_accuracy_predicted, c.token_accuracy_copy_history) {
            db += &format!(", tokens {:.1} % vs {:.1} %", 100.0 * p, 100.0 * h);
        }
        md += &format!(" {} | {db} | {:.1} |\n", c.action_error.map_or("—".into(), |e| format!("{e:.3}")), c.cpu_minutes);
    }
    md += &format!("\nShared stages (collection, VQ-VAE, encoding, the random p_θ1): {:.0} CPU minutes.\n", r.shared_cpu_minutes);
    md += &imagined_futures(&r.tasks, &r.cells);
    md
}

/// A table of the cells' GIFs of imagined futures, a row per cell that has
/// them and a column per task (links relative to the experiment's folder).
pub(super) fn imagined_futures(tasks: &[String], cells: &[CellResult]) -> String {
    if cells.iter().all(|c| c.gifs.is_empty()) {
        return String::new();
    }
    let mut md = String::from(
        "\n## Imagined futures (held-out clips)\n\nEach cell's offline diagnostic, one held-out clip per task: the history clip, \
         then the future that the policy imagined there (left) beside the real one (right).\n\n| p_θ1 | demos / task |",
    );
    for t in tasks {
        md += &format!(" {t} |");
    }
    md += "\n|---|---:|";
    md += &"---|".repeat(tasks.len());
    md += "\n";
    for c in cells.iter().filter(|c| !c.gifs.is_empty()) {
        md += &format!("| {} | {} |", c.variant, c.demos_per_task);
        for t in tasks {
            md += &match c.gifs.iter().find(|g| Path::new(g).file_name() == Some(vpdd_policy::offline::gif_name(t).as_ref())) {
                Some(g) => format!(" ![{} {t}]({g}) |", c.variant),
                None => " — |".into(),
            };
        }
        md += "\n";
    }
    md
}

/// `results.md`, `results.json` and `success.png` in `out`.
pub fn write_results(out: &Path, r: &ExperimentResults) -> Result<()> {
    vpdd_data::atomic::write(&out.join("results.json"), serde_json::to_string_pretty(r)?.as_bytes())?;
    vpdd_data::atomic::write(&out.join("results.md"), markdown(r).as_bytes())?;
    let series: Vec<vpdd_train::curves::BandSeries> = r
        .spec
        .variants
        .iter()
        .map(|&v| vpdd_train::curves::BandSeries {
            name: v.describe().into(),
            points: r
                .cells
                .iter()
                .filter(|c| c.variant == v.name())
                .map(|c| {
                    let [lo, hi] = c.eval.mean.ci95;
                    (c.demos_per_task as f64, c.eval.mean.rate, lo, hi)
                })
                .collect(),
        })
        .filter(|s| !s.points.is_empty())
        .collect();
    if !series.is_empty() {
        vpdd_train::curves::plot_bands(
            &out.join("success.png"),
            "Mean success against labelled demos",
            "demos per task",
            "success",
            &series,
        )?;
    }
    Ok(())
}
