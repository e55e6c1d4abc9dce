//! The run's report: `report.md` and `report.html` in the run folder, with
//! the config, time per stage, the VQ-VAE's figures, loss curves, the success
//! table, rollout GIFs beside imagined futures, and the commands to reproduce.

use crate::{RunLayout, RunOptions, StageRecord};
use anyhow::Result;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

fn relative(path: &Path, out: &Path) -> String {
    path.strip_prefix(out).unwrap_or(path).display().to_string()
}

/// The files of `dir` with extension `ext`, sorted, relative to `out`.
fn files_ending(dir: &Path, ext: &str, out: &Path) -> Vec<String> {
    let mut files: Vec<String> = std::fs::read_dir(dir)
        .map(|d| {
            d.filter_map(|e| e.ok())
                .map(|e| e.path())
                .filter(|p| p.extension().is_some_and(|x| x == ext))
                .map(|p| relative(&p, out))
                .collect()
        })
        .unwrap_or_default();
    files.sort();
    files
}

/// The last row of a metrics file that has `field`.
fn last_with(jsonl: &Path, field: &str) -> Option<serde_json::Value> {
    let text = std::fs::read_to_string(jsonl).ok()?;
    text.lines().rev().filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok()).find(|v| v.get(field).is_some())
}

pub fn write_report(opts: &RunOptions, at: &RunLayout, stages: &BTreeMap<String, StageRecord>) -> Result<PathBuf> {
    let out = &opts.out;
    let c = &opts.config;
    let mut md = format!("# vpdd run `{}`\n\nConfig hash `{}`; folder `{}`.\n\n", c.name, vpdd_config::Config::hash_of(c), out.display());
    md += "## Stages\n\n| stage | status | wall time | note |\n|---|---|---:|---|\n";
    let mut total = 0.0;
    let order =
        ["collect", "collect held-out", "ingest", "vqvae", "encode demos", "encode human", "pretrain", "finetune", "offline", "eval"];
    let mut names: Vec<&String> = stages.keys().collect();
    names.sort_by_key(|n| order.iter().position(|o| o == n).unwrap_or(order.len()));
    for name in names {
        let r = &stages[name];
        total += r.seconds;
        md += &format!("| {name} | {} | {:.0} s | {} |\n", r.status, r.seconds, r.note.replace('|', "/"));
    }
    md += &format!("| total | | {total:.0} s | time of the runs that made each output |\n\n");

    md += "## VQ-VAE\n\n";
    if let Some(m) = last_with(&at.vqvae.join("metrics.jsonl"), "held_out_psnr") {
        md += &format!(
            "Step {}: held-out PSNR {:.2} dB, held-out codes used {:.0} %, train PSNR {:.2} dB, perplexity {:.0}.\n\n",
            m["step"],
            m["held_out_psnr"].as_f64().unwrap_or(f64::NAN),
            100.0 * m["held_out_codes_used"].as_f64().unwrap_or(f64::NAN),
            m["psnr"].as_f64().unwrap_or(f64::NAN),
            m["perplexity"].as_f64().unwrap_or(f64::NAN)
        );
    }
    let mut images = Vec::new();
    for (title, dir) in [("VQ-VAE", &at.vqvae), ("pre-training (p_θ1)", &at.pretrain), ("fine-tuning (p_θ2)", &at.finetune)] {
        let png = dir.join("curves.png");
        if png.is_file() {
            images.push((title.to_string(), relative(&png, out)));
        }
    }
    md += "## Loss curves\n\n";
    for (title, path) in &images {
        md += &format!("**{title}**\n\n![{title}]({path})\n\n");
    }
    md += "## Offline diagnostic (held-out demos)\n\n";
    md += &std::fs::read_to_string(at.offline.join("offline.md")).unwrap_or_else(|_| "(not run)\n".into());
    md += "\n";
    for s in files_ending(&at.offline, "png", out).iter().chain(&files_ending(&at.offline, "gif", out)) {
        md += &format!("![{s}]({s})\n");
    }
    md += "\n## Success in Meta-World\n\n";
    let eval_md = std::fs::read_to_string(at.eval.join("eval.md")).unwrap_or_else(|_| "(no evaluation)\n".into());
    md += &eval_md;
    md += "\n## Rollouts (left: what the robot saw; right: the last frame of the future clip it imagined there)\n\n";
    for g in &files_ending(&at.eval, "gif", out) {
        md += &format!("![{g}]({g})\n");
    }
    let videos = files_ending(&at.eval, "mp4", out);
    if !videos.is_empty() {
        md += "\nThe same rollouts as MP4:\n\n";
        for v in &videos {
            md += &format!("[{v}]({v})\n");
        }
    }
    let cfg = &opts.config_arg;
    let o = out.display();
    md += &format!(
        "\n## Reproduce\n\n```sh\nvpdd run --config {cfg} --out {o}{videos}\n# or stage by stage:\nvpdd collect metaworld --config {cfg} --out {o}/demos\n\
vpdd vqvae train --config {cfg} --data {o}/demos --out {o}/vqvae\nvpdd vqvae encode --config {cfg} --data {o}/demos --checkpoint {o}/vqvae --out {o}/tokens\n\
vpdd pretrain --config {cfg} --tokens {o}/tokens --vqvae {o}/vqvae --out {o}/pretrain\n\
vpdd finetune --config {cfg} --tokens {o}/tokens --pretrained {o}/pretrain --out {o}/finetune\n\
vpdd eval metaworld --config {cfg} --vqvae {o}/vqvae --pretrained {o}/pretrain --finetuned {o}/finetune --out {o}/eval\n```\n",
        videos = opts.videos.as_ref().map(|v| format!(" --videos {}", v.display())).unwrap_or_default()
    );
    md += &format!("\n## Config\n\n```toml\n{}```\n", c.to_toml());
    let path = out.join("report.md");
    vpdd_data::atomic::write(&path, md.as_bytes())?;
    vpdd_data::atomic::write(&out.join("report.html"), html(&md).as_bytes())?;
    Ok(path)
}

/// A plain HTML rendering of the report's Markdown (headings, tables, images, code).
fn html(md: &str) -> String {
    let esc = |s: &str| s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;");
    let mut h = String::from("<!doctype html><meta charset=utf-8><title>vpdd report</title><style>body{font-family:sans-serif;max-width:70em;margin:auto}table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:2px 8px}img,video{image-rendering:pixelated;margin:4px;max-width:100%;height:auto}pre{overflow-x:auto}table{display:block;overflow-x:auto;max-width:100%}</style>\n");
    let (mut in_code, mut in_table) = (false, false);
    for line in md.lines() {
        if line.starts_with("```") {
            h += if in_code { "</pre>\n" } else { "<pre>" };
            in_code = !in_code;
            continue;
        }
        if in_code {
            h += &format!("{}\n", esc(line));
            continue;
        }
        let is_row = line.starts_with('|');
        if in_table && !is_row {
            h += "</table>\n";
            in_table = false;
        }
        if is_row {
            if line.contains("---") {
                continue;
            }
            if !in_table {
                h += "<table>";
                in_table = true;
            }
            let cells: Vec<&str> = line.trim_matches('|').split('|').collect();
            h += &format!("<tr>{}</tr>\n", cells.iter().map(|c| format!("<td>{}</td>", esc(c.trim()))).collect::<String>());
        } else if let Some(t) = line.strip_prefix("## ") {
            h += &format!("<h2>{}</h2>\n", esc(t));
        } else if let Some(t) = line.strip_prefix("# ") {
            h += &format!("<h1>{}</h1>\n", esc(t));
        } else if let Some(rest) = line.strip_prefix("![") {
            if let Some((alt, src)) = rest.split_once("](") {
                h += &format!("<img alt=\"{}\" src=\"{}\">\n", esc(alt), esc(src.trim_end_matches(')')));
            }
        } else if let Some(src) =
            line.strip_prefix('[').and_then(|r| r.split_once("](")).map(|(_, s)| s.trim_end_matches(')')).filter(|s| s.ends_with(".mp4"))
        {
            h += &format!("<video controls loop muted src=\"{}\"></video>\n", esc(src));
        } else if !line.trim().is_empty() {
            h += &format!("<p>{}</p>\n", esc(line).replace("**", ""));
        }
    }
    if in_table {
        h += "</table>\n";
    }
    h
}
