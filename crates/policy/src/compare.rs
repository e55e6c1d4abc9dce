//! Two evaluations of the same goals compared episode by episode: where
//! they agree says nothing about which policy is better, so the test is on
//! the discordant episodes alone (exact McNemar: under "no difference" each
//! discordant episode is a fair coin).

use crate::eval::{EpisodeResult, EvalReport};
use anyhow::{bail, Result};
use std::collections::BTreeMap;

/// One task's (or all tasks') paired counts.
#[derive(Debug, Clone, PartialEq)]
pub struct PairedRow {
    pub task: String,
    pub episodes: u32,
    pub successes_a: u32,
    pub successes_b: u32,
    /// Episodes that succeeded under A only, and under B only.
    pub only_a: u32,
    pub only_b: u32,
    /// Two-sided exact McNemar p of the discordant counts.
    pub p: f64,
}

/// P(X ≤ k) for X ~ Binomial(n, ½), summed in log space so that large n does not overflow.
fn binomial_half_cdf(k: u32, n: u32) -> f64 {
    let ln_choose = |n: u32, i: u32| -> f64 { (1..=i).map(|j| ((n - i + j) as f64 / j as f64).ln()).sum() };
    (0..=k.min(n)).map(|i| (ln_choose(n, i) - n as f64 * std::f64::consts::LN_2).exp()).sum::<f64>().min(1.0)
}

/// The two-sided exact McNemar p of `b` and `c` discordant pairs: twice the
/// smaller tail of Binomial(b + c, ½), at most 1 (1 when there is no discordant pair).
pub fn mcnemar_exact(b: u32, c: u32) -> f64 {
    (2.0 * binomial_half_cdf(b.min(c), b + c)).min(1.0)
}

fn row(task: &str, pairs: &[(&EpisodeResult, &EpisodeResult)]) -> PairedRow {
    let count = |f: &dyn Fn(&(&EpisodeResult, &EpisodeResult)) -> bool| pairs.iter().filter(|p| f(p)).count() as u32;
    let only_a = count(&|(a, b)| a.success && !b.success);
    let only_b = count(&|(a, b)| !a.success && b.success);
    PairedRow {
        task: task.to_string(),
        episodes: pairs.len() as u32,
        successes_a: count(&|(a, _)| a.success),
        successes_b: count(&|(_, b)| b.success),
        only_a,
        only_b,
        p: mcnemar_exact(only_a, only_b),
    }
}

/// The paired rows of `a` and `b` per task (in `a`'s order) and over all
/// tasks; refused unless both evaluated exactly the same (task, seed) episodes.
pub fn compare(a: &EvalReport, b: &EvalReport) -> Result<Vec<PairedRow>> {
    let key = |e: &EpisodeResult| (e.task.clone(), e.seed);
    let index = |r: &EvalReport| -> Result<BTreeMap<(String, u64), usize>> {
        let mut m = BTreeMap::new();
        for (i, e) in r.episodes.iter().enumerate() {
            if m.insert(key(e), i).is_some() {
                bail!("episode {} seed {} appears twice in one report", e.task, e.seed);
            }
        }
        Ok(m)
    };
    let (ia, ib) = (index(a)?, index(b)?);
    if let Some(k) = ia.keys().find(|k| !ib.contains_key(*k)).or_else(|| ib.keys().find(|k| !ia.contains_key(*k))) {
        bail!(
            "the reports did not evaluate the same goals ({} seed {} is in one only; {} and {} episodes): \
             a paired comparison needs the same tasks, episodes and eval.seed_offset",
            k.0,
            k.1,
            a.episodes.len(),
            b.episodes.len()
        );
    }
    let pairs: Vec<(&EpisodeResult, &EpisodeResult)> = a.episodes.iter().map(|e| (e, &b.episodes[ib[&key(e)]])).collect();
    let mut tasks: Vec<&str> = Vec::new();
    for e in &a.episodes {
        if !tasks.contains(&e.task.as_str()) {
            tasks.push(&e.task);
        }
    }
    let mut rows: Vec<PairedRow> =
        tasks.iter().map(|t| row(t, &pairs.iter().filter(|(e, _)| e.task == *t).copied().collect::<Vec<_>>())).collect();
    rows.push(row("all", &pairs));
    Ok(rows)
}

/// The rows as a Markdown table, A and B named.
pub fn markdown(rows: &[PairedRow], a: &str, b: &str) -> String {
    let mut s = format!("| task | {a} | {b} | only {a} | only {b} | exact McNemar p |\n|---|---:|---:|---:|---:|---:|\n");
    for r in rows {
        s += &format!(
            "| {} | {}/{} | {}/{} | {} | {} | {:.2} |\n",
            r.task, r.successes_a, r.episodes, r.successes_b, r.episodes, r.only_a, r.only_b, r.p
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exact_mcnemar_is_twice_the_binomial_tail() {
        // 17 against 10 discordant: 2·Σ_{i≤10} C(27, i) / 2^27 = 0.2478.
        let direct = 2.0 * (0..=10u64).map(|i| (1..=i).fold(1.0, |c, j| c * (27 - i + j) as f64 / j as f64)).sum::<f64>() / 2f64.powi(27);
        assert!((mcnemar_exact(17, 10) - direct).abs() < 1e-12 && (direct - 0.2478).abs() < 1e-4, "{direct}");
        assert_eq!(mcnemar_exact(10, 17), mcnemar_exact(17, 10));
        // 6 against 0: 2/64.
        assert!((mcnemar_exact(6, 0) - 2.0 / 64.0).abs() < 1e-12);
        assert_eq!(mcnemar_exact(0, 0), 1.0);
        assert_eq!(mcnemar_exact(5, 5), 1.0);
        // large counts stay finite
        assert!(mcnemar_exact(600, 500) < 0.01 && mcnemar_exact(600, 500) > 0.0);
    }

    fn report(outcomes: &[(&str, u64, bool)]) -> EvalReport {
        let episodes: Vec<EpisodeResult> = outcomes
            .iter()
            .map(|&(task, seed, success)| EpisodeResult { task: task.into(), seed, success, steps: 10, object: None, goal: None })
            .collect();
        serde_json::from_value(serde_json::json!({
            "tasks": [], "mean": { "task": "mean", "episodes": 0, "successes": 0, "rate": 0.0, "ci95": [0.0, 0.0], "mean_steps": 0.0 },
            "sample_steps": null, "ms_per_decision": 0.0, "ms_per_action": 0.0, "execute": 1, "decisions": 0,
            "wall_s": 0.0, "episodes_per_minute": 0.0, "episodes": episodes, "gifs": [],
        }))
        .unwrap()
    }

    #[test]
    fn episodes_pair_by_task_and_seed_whatever_their_order() {
        let a = report(&[("t", 1, true), ("t", 2, false), ("u", 3, true), ("u", 4, true)]);
        let b = report(&[("u", 4, false), ("t", 2, true), ("t", 1, true), ("u", 3, true)]);
        let rows = compare(&a, &b).unwrap();
        let counts: Vec<(&str, u32, u32, u32, u32)> =
            rows.iter().map(|r| (r.task.as_str(), r.successes_a, r.successes_b, r.only_a, r.only_b)).collect();
        assert_eq!(counts, vec![("t", 1, 2, 0, 1), ("u", 2, 1, 1, 0), ("all", 3, 3, 1, 1)]);
        let table = markdown(&rows, "M", "Y");
        assert!(table.contains("| only M | only Y |") && table.contains("| all | 3/4 | 3/4 | 1 | 1 | 1.00 |"), "{table}");
        let other = report(&[("t", 1, true), ("t", 2, false), ("u", 3, true), ("u", 5, true)]);
        let e = compare(&a, &other).unwrap_err().to_string();
        assert!(e.contains("did not evaluate the same goals") && e.contains("seed"), "{e}");
    }
}
