//! The server through a real socket: answers, batching of concurrent
//! clients, bad requests, and a Meta-World episode driven by the Python client.

use std::net::SocketAddr;
use std::time::Duration;
use vpdd_config::{ActionDecoding, Config};
use vpdd_policy::Policy;
use vpdd_serve::{frame_base64, load, spawn, ActRequest, RunningServer, ServeOptions};

const INSTRUCTIONS: [&str; 2] = ["press the button", "reach the goal position"];

fn micro() -> Config {
    let mut c = Config::preset("micro").unwrap();
    c.eval.action_decoding = ActionDecoding::Argmax;
    c
}

/// A random micro policy whose p_θ2 heads ignore their input and put bin 7
/// first, decoded by argmax: every answer must be bin 7 in every dimension.
fn bin_7_policy() -> anyhow::Result<Policy> {
    let p = Policy::random(&micro(), &INSTRUCTIONS)?;
    tch::no_grad(|| {
        for (name, mut v) in p.weights()[1].variables() {
            if name.starts_with("heads.") {
                let _ = v.zero_();
                if name.ends_with(".bias") {
                    let _ = v.get(7).fill_(8.0);
                }
            }
        }
    });
    Ok(p)
}

fn serve(window_ms: u64) -> RunningServer {
    let opts = ServeOptions { listen: SocketAddr::from(([127, 0, 0, 1], 0)), max_batch: 16, window: Duration::from_millis(window_ms) };
    spawn(bin_7_policy, &opts).unwrap()
}

fn bin_7_action() -> Vec<f32> {
    // The random policy's tokenizer is fitted to uniform bins over [-1, 1], the same every time.
    let p = Policy::random(&micro(), &INSTRUCTIONS).unwrap();
    p.tokenizer.decode(&[7; 4]).unwrap()
}

fn request(server: &RunningServer, frames: usize) -> ActRequest {
    let s = server.spec();
    let frame = vec![90u8; s.frame_bytes()];
    ActRequest { instruction: INSTRUCTIONS[1].into(), frames: vec![frame_base64(&frame); frames], proprio: Some(vec![0.0, 0.6, 0.2, 1.0]) }
}

#[test]
fn health_describes_the_policy_and_act_answers_with_its_decision() {
    let server = serve(2);
    let (status, h) = load::health(server.addr()).unwrap();
    assert_eq!(status, 200);
    assert_eq!(h["status"], "ok");
    assert_eq!((h["frame_size"].as_u64(), h["clip_frames"].as_u64(), h["proprio_dims"].as_u64()), (Some(32), Some(4), Some(4)));
    assert_eq!(h["tasks"]["reach-v3"], INSTRUCTIONS[1]);
    let want = bin_7_action();
    // One frame (an episode's first step) and a whole clip both answer.
    for frames in [1, 4] {
        let a = load::act(server.addr(), &request(&server, frames)).unwrap();
        assert_eq!(a.plan.len(), 4, "H planned actions");
        assert!(a.plan.iter().all(|step| *step == want), "{:?} against {want:?}", a.plan);
        assert_eq!(a.action, a.plan[0]);
        assert_eq!(a.batch, 1);
        let l = &a.latency_ms;
        assert!(l.policy > 0.0 && l.queue >= 0.0 && l.total >= l.queue + l.policy, "{l:?}");
    }
    let (_, h) = load::health(server.addr()).unwrap();
    assert_eq!((h["requests"].as_u64(), h["batches"].as_u64(), h["errors"].as_u64()), (Some(2), Some(2), Some(0)));
    server.stop().unwrap();
}

#[test]
fn concurrent_clients_are_answered_in_shared_batches() {
    let server = serve(20);
    let r = load::load_test(server.addr(), 8, 3, &request(&server, 4)).unwrap();
    let (_, h) = load::health(server.addr()).unwrap();
    assert_eq!(h["requests"].as_u64(), Some(24));
    let batches = h["batches"].as_u64().unwrap();
    assert!(batches < 24 && h["largest_batch"].as_u64().unwrap() >= 2, "no batching: {h}");
    assert!(r.mean_batch > 1.0, "{r:?}");
    assert!(r.client_ms.p50 > 0.0 && r.client_ms.p50 <= r.client_ms.p99, "{r:?}");
}

#[test]
fn bad_requests_get_an_error_answer_and_the_server_keeps_serving() {
    let server = serve(2);
    let addr = server.addr();
    let good = serde_json::to_value(request(&server, 2)).unwrap();
    let with = |key: &str, value: serde_json::Value| {
        let mut v = good.clone();
        v[key] = value;
        v.to_string()
    };
    let cases: Vec<(&str, String, u16, &str)> = vec![
        ("/act", "{not json".into(), 400, "not an /act request"),
        ("/act", "{}".into(), 400, "missing field"),
        ("/act", with("instruction", "fly to the moon".into()), 400, "unknown instruction"),
        ("/act", with("frames", serde_json::json!([frame_base64(&[1, 2, 3])])), 400, "raw RGB bytes"),
        ("/act", with("proprio", serde_json::json!([1.0])), 400, "proprio"),
        ("/act", with("extra", 1.into()), 400, "unknown field"),
        ("/nowhere", "{}".into(), 404, "no such endpoint"),
        ("/health", "{}".into(), 405, "GET /health"),
    ];
    for (path, body, status, says) in &cases {
        let (got, v) = load::post_raw(addr, path, body).unwrap();
        assert_eq!(got, *status, "{path} {body}: {v}");
        assert!(v["error"].as_str().unwrap_or("").contains(says), "{path} {body}: {v}");
    }
    // Still answering, and the refusals were counted.
    load::act(addr, &request(&server, 4)).unwrap();
    let (_, h) = load::health(addr).unwrap();
    assert_eq!(h["errors"].as_u64(), Some(6), "{h}");
}

#[test]
fn the_python_client_drives_a_meta_world_episode_through_the_server() {
    let server = serve(2);
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/../../python/serve_client.py");
    let out = std::process::Command::new(vpdd_sim::find_python())
        .args([script, "--url", &format!("http://{}", server.addr()), "--task", "reach-v3", "--max-steps", "6", "--seed", "3"])
        .output()
        .expect("python runs");
    let (stdout, stderr) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "{stdout}\n{stderr}");
    // 6 steps at 2 executed actions per decision: 3 decisions.
    assert!(stdout.contains("reach-v3: 6 steps, 3 decisions"), "{stdout}\n{stderr}");
    let (_, h) = load::health(server.addr()).unwrap();
    assert_eq!(h["requests"].as_u64(), Some(3), "{h}");
}
