//! Meta-World in a Python process that this crate starts and drives over
//! stdin/stdout (the protocol is documented in `python/metaworld_server.py`:
//! one JSON header line per reply, then the raw RGB bytes of a frame).
//!
//! Every reply has a deadline; a process that dies, hangs or speaks garbage
//! is an error that carries the tail of its stderr, and [`MetaWorld`]
//! restarts a dead process at the next episode.

mod client;
pub mod collect;
mod protocol;
pub mod tasks;

pub use client::{find_python, EnvSpec, MetaWorld, SimProcess, Step, VisualShift};
pub use collect::{collect_demos, CollectOptions, TaskSummary};
pub use protocol::{read_reply, Reply, SimError};

/// The server script, embedded so the binary needs no source tree at run time.
pub const SERVER_SCRIPT: &str = include_str!("../../../python/metaworld_server.py");

/// Proprioceptive values per step: the end-effector position (3) and the
/// gripper opening (1), the first four entries of Meta-World's state vector.
/// The rest of that vector (object and goal positions) is privileged and is
/// never given to a policy.
pub const PROPRIO_DIMS: usize = 4;

/// Where a Meta-World state vector puts the task's (first) object and the
/// goal: entries 4..7 and 36..39 of its 39. Privileged: reports use it to
/// show where a policy fails, a policy never sees it.
pub fn object_and_goal(state: &[f64]) -> Option<([f32; 3], [f32; 3])> {
    if state.len() != 39 {
        return None;
    }
    let at = |i: usize| [state[i] as f32, state[i + 1] as f32, state[i + 2] as f32];
    Some((at(4), at(36)))
}

/// The proprioception of a Meta-World state vector.
pub fn proprio_of(state: &[f64]) -> Result<Vec<f32>, SimError> {
    match state.get(..PROPRIO_DIMS) {
        Some(p) => Ok(p.iter().map(|&x| x as f32).collect()),
        None => Err(SimError::Protocol {
            reason: format!("a state vector of {} values, expected Meta-World's 39", state.len()),
            stderr: String::new(),
        }),
    }
}
