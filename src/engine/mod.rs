//! The numerical engine: maps, environment, sensor, policy network, GPOMDP,
//! CONJPOMDP/GSEARCH, exact optima and evaluation.
//!
//! Pure Rust with no async runtime, database or transport, so a robot can
//! embed it. Tour:
//! - [`map`]: grids, text form, presets;
//! - [`env`]: agents moving, rewards and schemes;
//! - [`sensor`]: the ring sensor, precomputed per map;
//! - [`policy`]: the tanh/softmax network and its score;
//! - [`gpomdp`]: gradient estimates (trace reference and fast form);
//! - [`conj`]: CONJPOMDP + GSEARCH (and Adam, OLPOMDP) as a resumable state machine;
//! - [`olpomdp`]: the online form, theta moving every step;
//! - [`optimal`]: exact single- and two-agent optima;
//! - [`eval`]: evaluation of final policies;
//! - [`spec`]: the experiment spec and its validation;
//! - [`experiment`]: runs in parallel and the thesis-style summary;
//! - [`signing`]: the signed byte string of a published policy.

pub mod batch;
pub mod conj;
pub mod cost;
pub mod env;
pub mod eval;
pub mod experiment;
pub mod fastmath;
pub mod generate;
pub mod gpomdp;
pub mod map;
pub mod olpomdp;
pub mod optimal;
pub mod policy;
pub mod problem;
pub mod rng;
pub mod sensor;
pub mod signing;
pub mod spec;
pub mod sweep;

use std::sync::atomic::{AtomicBool, Ordering};

pub use spec::SpecError;

/// Work given up because its caller raised a stop flag (cancel, shutdown);
/// nothing it would have produced was kept.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
#[error("interrupted by a stop request")]
pub struct Interrupted;

/// Err once `stop` is raised. A relaxed load: the flag orders no other data,
/// and seeing it a few steps late is harmless.
#[inline]
pub(crate) fn check_stop(stop: Option<&AtomicBool>) -> Result<(), Interrupted> {
    match stop {
        Some(flag) if flag.load(Ordering::Relaxed) => Err(Interrupted),
        _ => Ok(()),
    }
}

/// Time steps (or estimate rows) between two looks at a stop flag: few enough
/// that even the largest spec (8 agents, 512 hidden nodes, a wide window)
/// looks well within a second, many enough that the load is noise.
pub(crate) const STOP_CHECK_STEPS: usize = 64;

/// Errors of the engine.
#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    #[error(transparent)]
    Spec(#[from] SpecError),
    #[error("exact optimum unavailable: {0}")]
    OptimumUnavailable(String),
    #[error("bad checkpoint: {0}")]
    BadCheckpoint(String),
    #[error(transparent)]
    Interrupted(#[from] Interrupted),
}
