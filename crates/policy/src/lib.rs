//! The policy side of the pipeline: the closed-loop VPDD policy
//! ([`policy`]), the Video-MTDT baseline ([`mtdt`]), their evaluation in Meta-World ([`eval`]) and on held-out demos
//! ([`offline`]), where in the scene it fails ([`placement`]), and video
//! prediction ([`predict`]).

pub mod compare;
pub mod eval;
pub mod features;
pub mod mtdt;
pub mod offline;
pub mod placement;
pub mod policy;
pub mod predict;

pub use eval::{evaluate, Actor, EvalOptions, EvalReport};
pub use policy::{predict_future, Decision, DecisionTimes, Policy};
