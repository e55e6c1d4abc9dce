//! What the exact-resume and data-parallel tests of the three training stages share.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};
use tch::{Kind, Tensor};
use vpdd_dist::Collective;

/// The tensors of a safetensors file, by name, as raw bytes.
pub fn tensors_of(path: &Path) -> Vec<(String, Vec<u8>)> {
    let mut named = Tensor::read_safetensors(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    named.sort_by(|a, b| a.0.cmp(&b.0));
    named
        .into_iter()
        .map(|(n, t)| {
            let t = t.contiguous();
            let mut bytes = vec![0u8; t.numel() * t.kind().elt_size_in_bytes()];
            t.copy_data_u8(&mut bytes, t.numel());
            (n, bytes)
        })
        .collect()
}

/// The ignored test `child` of this test binary with `env`, in a process of
/// its own: the torch generator is global, and the other tests of this binary
/// draw from it on other threads.
fn child_command(child: &str, env: &[(&str, &Path)]) -> Command {
    let mut cmd = Command::new(std::env::current_exe().unwrap());
    cmd.args(["--exact", child, "--ignored", "--nocapture"]).stdout(Stdio::null()).stderr(Stdio::piped());
    for (k, v) in env {
        cmd.env(k, v);
    }
    cmd
}

/// Runs the ignored test `child` (see [`child_command`]) to its end.
pub fn run_child(child: &str, env: &[(&str, &Path)]) {
    let out = child_command(child, env).output().unwrap();
    assert!(out.status.success(), "{child} failed: {}", String::from_utf8_lossy(&out.stderr));
}

/// Runs the ignored test `child` of this test binary with `env`, SIGKILLs it
/// once `committed_step()` reports at least `after` (wherever the run is
/// then), and returns the committed step at the kill, which must be short of
/// `total` (else the test would see no resume).
pub fn kill_child_run(child: &str, env: &[(&str, &Path)], after: u64, total: u64, committed_step: impl Fn() -> Option<u64>) -> u64 {
    let mut run = child_command(child, env).spawn().unwrap();
    let started = Instant::now();
    while committed_step().map_or(true, |s| s < after) {
        assert!(started.elapsed().as_secs() < 300, "{child}: no checkpoint after 5 minutes");
        if run.try_wait().unwrap().is_some() {
            let mut err = String::new();
            std::io::Read::read_to_string(&mut run.stderr.take().unwrap(), &mut err).unwrap();
            panic!("{child}: the run ended before it was killed: {err}");
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    run.kill().unwrap();
    run.wait().unwrap();
    let at = committed_step().unwrap();
    assert!(at < total, "{child}: killed after its end (step {at}); the test saw no resume");
    at
}

/// The files of two runs hold the same tensors, bit for bit.
pub fn assert_same_tensors(straight: &Path, resumed: &Path, files: &[&str], what: &str) {
    for file in files {
        let (a, b) = (tensors_of(&straight.join(file)), tensors_of(&resumed.join(file)));
        assert_eq!(a.iter().map(|t| &t.0).collect::<Vec<_>>(), b.iter().map(|t| &t.0).collect::<Vec<_>>(), "{what} {file}");
        for ((name, ta), (_, tb)) in a.iter().zip(&b) {
            assert!(ta == tb, "{what} {file}: {name} differs between the straight and the killed-and-resumed run");
        }
    }
}

/// Nothing pending or temporary is left in `dir`.
pub fn assert_no_leftovers(dir: &Path) {
    let left: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains(".next-") || n.ends_with(".tmp"))
        .collect();
    assert!(left.is_empty(), "{}: {left:?} left behind", dir.display());
}

/// The steps that a stage folder's `metrics.jsonl` logged, in order.
pub fn steps_logged(dir: &Path) -> Vec<u64> {
    std::fs::read_to_string(dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["step"].as_u64().unwrap())
        .collect()
}

/// The weights in `file` of a stage folder, by name.
fn weights_of(dir: &Path, file: &str) -> Vec<(String, Tensor)> {
    let mut w = Tensor::read_safetensors(dir.join(file)).unwrap();
    w.sort_by(|a, b| a.0.cmp(&b.0));
    assert!(!w.is_empty(), "{}: no weights", dir.join(file).display());
    w
}

/// Which of the weights `w` (of the stage folder `dir`, flattened in order)
/// float rounding alone should move between runs: all but those whose
/// gradient is float noise around zero, and batch norm's running statistics.
/// A weight of no gradient (a key's bias, which softmax ignores; a bias that
/// feeds a batch norm, which removes it) has its Adam second moment at
/// rounding level (< 1e-12 where real ones are > 1e-8), and Adam moves it by
/// up to lr a step whatever the noise's size; the running statistics follow
/// such biases, and their unbiased variance counts each rank's own rows.
fn weights_with_a_gradient(dir: &Path, w: &[(String, Tensor)]) -> Tensor {
    let moments: std::collections::HashMap<String, Tensor> =
        Tensor::read_safetensors(dir.join("optimizer.safetensors")).unwrap().into_iter().collect();
    let masks: Vec<Tensor> = w
        .iter()
        .map(|(n, t)| match moments.get(&format!("v.{n}")) {
            Some(v) => v.reshape([-1]).ge(1e-12),
            None if n.ends_with("running_mean") || n.ends_with("running_var") => t.reshape([-1]).zeros_like().to_kind(Kind::Bool),
            None => t.reshape([-1]).ones_like().to_kind(Kind::Bool),
        })
        .collect();
    Tensor::cat(&masks, 0)
}

/// `train` as one process (world 1) or as `world` ranks that are threads
/// summing exactly: each rank's result.
pub fn on_ranks<T: Send>(world: usize, train: impl Fn(&dyn Collective) -> T + Sync) -> Vec<T> {
    if world == 1 {
        return vec![train(&vpdd_dist::Single)];
    }
    std::thread::scope(|s| {
        let train = &train;
        let handles: Vec<_> = vpdd_dist::threads::thread_ranks(world).into_iter().map(|rank| s.spawn(move || train(&rank))).collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    })
}

/// The stage that `train(out, world, steps, resume)` runs, trained 4 steps
/// by 1, 2 and 4 ranks and by 2 ranks then resumed alone, in folders under
/// `root`: each step is logged once (rank 0 alone writes), and every run
/// ends at the weights (`file`) of one process, up to float summation
/// order, with the same loss at every step; a batch that does not split over
/// 3 ranks is refused by every rank. A run of 0 steps gives the initial weights.
pub fn assert_ranks_take_the_steps_of_one_process(
    root: &Path,
    file: &str,
    lr: f64,
    train: impl Fn(&Path, usize, u64, bool) -> Vec<anyhow::Result<()>>,
) {
    let name = root.file_name().unwrap().to_string_lossy().into_owned();
    let dir = |what: &str| root.join(what);
    let (one, two, four, resumed, init) = (dir("1"), dir("2"), dir("4"), dir("2then1"), dir("0"));
    for (dir, world) in [(&one, 1), (&two, 2), (&four, 4)] {
        assert!(train(dir, world, 4, false).iter().all(|r| r.is_ok()), "{name}, world {world}");
        assert_eq!(steps_logged(dir), vec![1, 2, 3, 4], "{name}, world {world}: each step logged once");
    }
    // 2 ranks to step 2, then one process to step 4
    assert!(train(&resumed, 2, 2, false).iter().all(|r| r.is_ok()));
    assert!(train(&resumed, 1, 4, true).iter().all(|r| r.is_ok()));
    assert!(train(&init, 1, 0, false)[0].is_ok());
    let w1 = weights_of(&one, file);
    let moved =
        w1.iter().zip(weights_of(&init, file)).map(|((_, a), (_, b))| (a - b).abs().sum(Kind::Double).double_value(&[])).sum::<f64>()
            / w1.iter().map(|(_, a)| a.numel() as f64).sum::<f64>();
    let all = |ws: &[(String, Tensor)]| Tensor::cat(&ws.iter().map(|(_, t)| t.reshape([-1]).to_kind(Kind::Double)).collect::<Vec<_>>(), 0);
    let compared = weights_with_a_gradient(&one, &w1);
    let left_out = compared.numel() as i64 - compared.sum(Kind::Int64).int64_value(&[]);
    for (dir, what) in [(&two, "2 ranks"), (&four, "4 ranks"), (&resumed, "2 ranks, then resumed alone")] {
        let w = weights_of(dir, file);
        let diff = (all(&w1) - all(&w)).abs().masked_select(&compared);
        let (mean, worst) = (diff.mean(Kind::Double).double_value(&[]), diff.max().double_value(&[]));
        let off = diff.gt(1e-6).sum(Kind::Int64).int64_value(&[]) as f64 / diff.numel() as f64;
        eprintln!(
            "{name}, {what}: mean difference {mean:.1e}, {:.2} % over 1e-6, largest {worst:.1e}; moved {moved:.1e} on average; {} weights compared, {left_out} left out",
            off * 100.0,
            diff.numel()
        );
        assert!(
            mean < moved * 1e-4 && off < 0.005 && worst < lr / 20.0,
            "{name}, {what}: weights {mean:e} on average from one process's, {off:.4} of them by over 1e-6, at most {worst:e}; training moved them {moved:e} on average"
        );
    }
    // the same loss at every step (the ranks' mean is the global batch's mean)
    let losses = |dir: &Path| -> Vec<f64> {
        std::fs::read_to_string(dir.join("metrics.jsonl"))
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["loss"].as_f64().unwrap())
            .collect()
    };
    for (a, b) in losses(&one).iter().zip(losses(&four)) {
        assert!((a - b).abs() <= 1e-5 * a.abs().max(1.0), "{name}: loss {a} alone, {b} over 4 ranks");
    }
    let three = dir("3");
    for r in train(&three, 3, 4, false) {
        let e = format!("{:#}", r.unwrap_err());
        assert!(e.contains("does not split evenly over 3 ranks"), "{name}: {e}");
    }
    std::fs::remove_dir_all(root).unwrap();
}
