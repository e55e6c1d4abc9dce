//! Where a policy fails: closed-loop success against the start position of
//! the task's object and goal (Meta-World's privileged state, recorded per
//! episode by [`crate::eval`]). A policy that reads the scene coarsely
//! succeeds near the middle of the range its demos covered and fails towards
//! its ends; the mean success rate cannot show that, this table can.

use crate::eval::{env_spec, EpisodeResult};
use anyhow::Result;
use std::path::Path;
use std::time::Duration;
use vpdd_config::Config;
use vpdd_sim::MetaWorld;

const COORDINATES: [&str; 6] = ["object x", "object y", "object z", "goal x", "goal y", "goal z"];

/// One task's success split by the start coordinate most tied to it.
#[derive(Debug, Clone, PartialEq)]
pub struct Placement {
    pub task: String,
    /// Which coordinate (`object x` … `goal z`).
    pub coordinate: &'static str,
    /// Its range over the task's episodes (m).
    pub range: [f64; 2],
    /// (successes, episodes) in the lowest, middle and highest third of it.
    pub thirds: [(u32, u32); 3],
    /// The strongest correlation of success with the coordinate (`linear`)
    /// or with its distance from the median (`from the middle`).
    pub correlation: f64,
    pub form: &'static str,
    /// The same episodes split by a second coordinate as well, when one is
    /// tied to success and does not move with the first.
    pub grid: Option<Grid>,
}

/// Success over the thirds of two start coordinates at once: a failure
/// region that one coordinate's thirds blur (window-open fails for windows
/// far to the left *or* far back) shows as a corner of the grid.
#[derive(Debug, Clone, PartialEq)]
pub struct Grid {
    /// The second coordinate (the columns; the rows are [`Placement::coordinate`]).
    pub coordinate: &'static str,
    pub correlation: f64,
    pub form: &'static str,
    /// (successes, episodes) by (third of the first coordinate, third of the second).
    pub cells: [[(u32, u32); 3]; 3],
}

/// Two coordinates correlated this strongly over a task's episodes are one
/// placement measured twice (window-open's goal x is its object x + 0.2 m).
const SAME_PLACEMENT: f64 = 0.9;

/// Pearson correlation of `y` with `x` (None when either is constant).
fn correlation(x: &[f64], y: &[f64]) -> Option<f64> {
    let n = x.len() as f64;
    let (mx, my) = (x.iter().sum::<f64>() / n, y.iter().sum::<f64>() / n);
    let cov: f64 = x.iter().zip(y).map(|(a, b)| (a - mx) * (b - my)).sum();
    let (vx, vy): (f64, f64) = (x.iter().map(|a| (a - mx).powi(2)).sum(), y.iter().map(|b| (b - my).powi(2)).sum());
    (vx > 1e-12 && vy > 1e-12).then(|| cov / (vx * vy).sqrt())
}

fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let n = s.len();
    if n % 2 == 1 {
        s[n / 2]
    } else {
        (s[n / 2 - 1] + s[n / 2]) / 2.0
    }
}

/// Per task (in order of first appearance), the split of success by the
/// start coordinate whose value, or distance from the middle, correlates
/// most with it. Tasks whose episodes all succeed or all fail, or that carry
/// no placement, are left out: nothing there to explain.
pub fn placements(episodes: &[EpisodeResult]) -> Vec<Placement> {
    let mut tasks: Vec<&str> = Vec::new();
    for e in episodes {
        if !tasks.contains(&e.task.as_str()) {
            tasks.push(&e.task);
        }
    }
    tasks.into_iter().filter_map(|t| task_placement(t, episodes.iter().filter(|e| e.task == t).collect())).collect()
}

/// The coordinate (not excluded) whose value, or distance from its median,
/// correlates most strongly with success: (correlation, index, form).
fn strongest(columns: &[Vec<f64>], success: &[f64], excluded: impl Fn(usize) -> bool) -> Option<(f64, usize, &'static str)> {
    let mut best: Option<(f64, usize, &'static str)> = None;
    for (i, x) in columns.iter().enumerate().filter(|(i, _)| !excluded(*i)) {
        let m = median(x);
        let from_middle: Vec<f64> = x.iter().map(|v| (v - m).abs()).collect();
        for (r, form) in [(correlation(x, success), "linear"), (correlation(&from_middle, success), "from the middle")] {
            if let Some(r) = r.filter(|r| best.is_none_or(|b| r.abs() > b.0.abs())) {
                best = Some((r, i, form));
            }
        }
    }
    best
}

/// Each episode's third (0, 1, 2) of `x`, by rank, so that the thirds hold
/// equal counts whatever the spread of the values.
fn thirds_by_rank(x: &[f64]) -> Vec<usize> {
    let mut order: Vec<usize> = (0..x.len()).collect();
    order.sort_by(|&a, &b| x[a].total_cmp(&x[b]));
    let mut third = vec![0; x.len()];
    for (rank, &e) in order.iter().enumerate() {
        third[e] = rank * 3 / x.len();
    }
    third
}

fn task_placement(task: &str, eps: Vec<&EpisodeResult>) -> Option<Placement> {
    let coords: Vec<[f64; 6]> = eps
        .iter()
        .map(|e| {
            let (o, g) = (e.object?, e.goal?);
            Some([o[0], o[1], o[2], g[0], g[1], g[2]].map(|v| v as f64))
        })
        .collect::<Option<_>>()?;
    let columns: Vec<Vec<f64>> = (0..COORDINATES.len()).map(|i| coords.iter().map(|c| c[i]).collect()).collect();
    let success: Vec<f64> = eps.iter().map(|e| e.success as u8 as f64).collect();
    let (r, i, form) = strongest(&columns, &success, |_| false)?;
    let rows = thirds_by_rank(&columns[i]);
    let mut thirds = [(0u32, 0u32); 3];
    for (e, &t) in rows.iter().enumerate() {
        thirds[t].0 += eps[e].success as u32;
        thirds[t].1 += 1;
    }
    let same_placement = |j: usize| j == i || correlation(&columns[i], &columns[j]).unwrap_or(0.0).abs() > SAME_PLACEMENT;
    let grid = strongest(&columns, &success, same_placement).map(|(rj, j, form)| {
        let mut cells = [[(0u32, 0u32); 3]; 3];
        for (e, (&a, &b)) in rows.iter().zip(&thirds_by_rank(&columns[j])).enumerate() {
            cells[a][b].0 += eps[e].success as u32;
            cells[a][b].1 += 1;
        }
        Grid { coordinate: COORDINATES[j], correlation: rj, form, cells }
    });
    let range = columns[i].iter().fold([f64::INFINITY, f64::NEG_INFINITY], |[lo, hi], &v| [lo.min(v), hi.max(v)]);
    Some(Placement { task: task.into(), coordinate: COORDINATES[i], range, thirds, correlation: r, form, grid })
}

/// Fills in the start placements of episodes recorded without them (files
/// written before they were recorded) by resetting a simulator rendered as
/// `config` renders at each episode's task and seed: Meta-World draws the
/// goal from the seed.
pub fn fill_placements(episodes: &mut [EpisodeResult], config: &Config, python: &Path, timeout: Duration) -> Result<()> {
    let mut env: Option<MetaWorld> = None;
    for e in episodes.iter_mut().filter(|e| e.object.is_none() || e.goal.is_none()) {
        let spec = env_spec(config, &e.task, config.eval.max_steps);
        match &mut env {
            Some(env) => env.set_spec(spec)?,
            None => env = Some(MetaWorld::new(spec, python, timeout)?),
        }
        let first = env.as_mut().expect("made above").reset(e.seed)?;
        let placement = vpdd_sim::object_and_goal(&first.state)
            .ok_or_else(|| anyhow::anyhow!("{}: a state of {} values, not Meta-World's 39", e.task, first.state.len()))?;
        (e.object, e.goal) = (Some(placement.0), Some(placement.1));
    }
    Ok(())
}

/// The Markdown table of [`placements`] (empty when there is none).
pub fn placement_table(episodes: &[EpisodeResult]) -> String {
    let rows = placements(episodes);
    if rows.is_empty() {
        return String::new();
    }
    let mut s = String::from(
        "\nSuccess by where the scene was at the start (the start coordinate most correlated with success, \
         its value or its distance from the middle; episodes sorted by it into thirds):\n\n\
         | task | coordinate | range (m) | lowest third | middle third | highest third | correlation |\n\
         |---|---|---:|---:|---:|---:|---:|\n",
    );
    for p in &rows {
        let [a, b, c] = p.thirds.map(|(k, n)| format!("{k}/{n}"));
        s += &format!(
            "| {} | {} | {:.3} – {:.3} | {a} | {b} | {c} | {:+.2} ({}) |\n",
            p.task, p.coordinate, p.range[0], p.range[1], p.correlation, p.form
        );
    }
    s + &grid_tables(&rows)
}

/// The two-coordinate splits of [`Grid`], one small table per task that has one.
fn grid_tables(rows: &[Placement]) -> String {
    let mut s = String::new();
    for p in rows {
        let Some(g) = &p.grid else { continue };
        if s.is_empty() {
            s += "\nThe same episodes split by a second start coordinate as well (the one most correlated with success \
                  among those that do not move with the first; rows: the first's thirds, columns: the second's):\n";
        }
        s += &format!(
            "\n| {}: {} ↓, {} → ({:+.2}, {}) | lowest third | middle third | highest third |\n|---|---:|---:|---:|\n",
            p.task, p.coordinate, g.coordinate, g.correlation, g.form
        );
        for (name, row) in ["lowest third", "middle third", "highest third"].iter().zip(&g.cells) {
            let [a, b, c] = row.map(|(k, n)| format!("{k}/{n}"));
            s += &format!("| {name} | {a} | {b} | {c} |\n");
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn episode(task: &str, object_x: f32, goal_y: f32, success: bool) -> EpisodeResult {
        EpisodeResult { task: task.into(), seed: 0, success, steps: 1, object: Some([object_x, 0.6, 0.1]), goal: Some([0.0, goal_y, 0.2]) }
    }

    #[test]
    fn failures_at_both_ends_are_tied_to_the_distance_from_the_middle() {
        // Success exactly when the object is near the middle of its range; the
        // goal's y varies too, unrelated to success.
        let eps: Vec<EpisodeResult> = (0..30)
            .map(|i| {
                let x = -0.1 + 0.2 * i as f32 / 29.0;
                episode("button", x, 0.8 + 0.05 * ((i * 7 % 11) as f32 / 10.0), x.abs() < 0.035)
            })
            .collect();
        let p = &placements(&eps)[0];
        assert_eq!((p.coordinate, p.form), ("object x", "from the middle"));
        assert!(p.correlation < -0.8, "{p:?}");
        assert_eq!(p.thirds, [(0, 10), (10, 10), (0, 10)]);
        assert!((p.range[0] + 0.1).abs() < 1e-6 && (p.range[1] - 0.1).abs() < 1e-6);
    }

    #[test]
    fn failures_at_one_end_are_tied_to_the_value_and_uniform_tasks_are_left_out() {
        let mut eps: Vec<EpisodeResult> = (0..12).map(|i| episode("door", 0.2 + 0.01 * i as f32, 0.8, i < 8)).collect();
        eps.extend((0..5).map(|i| episode("drawer", 0.01 * i as f32, 0.8, true)));
        eps.push(EpisodeResult { object: None, ..episode("reach", 0.0, 0.8, true) });
        eps.push(EpisodeResult { object: None, ..episode("reach", 0.1, 0.8, false) });
        let rows = placements(&eps);
        assert_eq!(rows.len(), 1, "{rows:?}");
        assert_eq!((rows[0].task.as_str(), rows[0].coordinate, rows[0].form), ("door", "object x", "linear"));
        assert!(rows[0].correlation < -0.7);
        assert_eq!(rows[0].thirds, [(4, 4), (4, 4), (0, 4)]);
        assert!(placement_table(&eps).contains("| door | object x | 0.200 – 0.310 | 4/4 | 4/4 | 0/4 |"));
        assert_eq!(placement_table(&eps[12..]), "");
    }

    #[test]
    fn a_second_coordinate_splits_the_first_s_thirds_and_a_copy_of_the_first_is_not_it() {
        // Window-open's shape: the goal is the object moved 0.2 m in x, so goal
        // x is object x again. Failure for the lowest third of x, and for the
        // farthest y where x is not high.
        let eps: Vec<EpisodeResult> = (0..36)
            .map(|i| {
                let (x, y) = ((i % 6) as f32, (i / 6) as f32);
                let success = x >= 2.0 && y != 5.0;
                EpisodeResult {
                    task: "window".into(),
                    seed: i as u64,
                    success,
                    steps: 1,
                    object: Some([0.01 * x, 0.6, 0.1]),
                    goal: Some([0.01 * x + 0.2, 0.7 + 0.01 * y, 0.2]),
                }
            })
            .collect();
        let p = &placements(&eps)[0];
        assert_eq!((p.coordinate, p.form), ("object x", "linear"));
        assert_eq!(p.thirds, [(0, 12), (10, 12), (10, 12)]);
        let g = p.grid.as_ref().expect("goal y is tied to success too");
        assert_eq!((g.coordinate, g.form), ("goal y", "linear"));
        assert!(g.correlation < 0.0, "{g:?}");
        assert_eq!(g.cells, [[(0, 4), (0, 4), (0, 4)], [(4, 4), (4, 4), (2, 4)], [(4, 4), (4, 4), (2, 4)]]);
        let table = placement_table(&eps);
        assert!(table.contains("| window: object x ↓, goal y → ("), "{table}");
        assert!(table.contains("| middle third | 4/4 | 4/4 | 2/4 |"), "{table}");
    }

    #[test]
    fn episodes_written_before_placements_still_read() {
        let e: EpisodeResult = serde_json::from_str(r#"{"task": "a", "seed": 1, "success": true, "steps": 3}"#).unwrap();
        assert_eq!((e.object, e.goal), (None, None));
    }

    #[test]
    fn correlation_matches_the_formula() {
        let (x, y) = ([1.0, 2.0, 3.0, 4.0], [0.0, 0.0, 1.0, 1.0]);
        // cov = 2, var x = 5, var y = 1
        assert!((correlation(&x, &y).unwrap() - 2.0 / 5f64.sqrt()).abs() < 1e-12);
        assert_eq!(correlation(&x, &[1.0; 4]), None);
    }
}
