//! What the exact-resume tests of the three training stages share.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};
use tch::Tensor;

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
