//! The numerical engine: maps, environment, sensor, policy network, GPOMDP,
//! CONJPOMDP/GSEARCH, exact optima and evaluation.
//!
//! Pure Rust with no async runtime, database or transport, so a robot can
//! embed it. Tour:
//! - [`map`]: grids, text form, presets; [`generate`]: seeded generated maps;
//!   [`distribution`]: training on many generated maps, and held-out ones;
//! - [`env`]: agents moving, rewards and schemes;
//! - [`sensor`]: the ring sensor, precomputed per map; [`situation`]: what
//!   a robot reports when it asks for an action, checked;
//! - [`policy`]: the tanh/softmax network and its score ([`fastmath`]: its
//!   deterministic kernels);
//! - [`problem`]: a compiled experiment, what never changes while it trains;
//! - [`gpomdp`]: gradient estimates (trace reference and fast form; `outer`:
//!   their weight-gradient products);
//!   [`batch`]: several rollouts averaged into one estimate;
//! - [`train`]: one run as a resumable state machine: CONJPOMDP + GSEARCH,
//!   Adam, OLPOMDP (the online form), the checkpoint format;
//! - [`optimal`]: exact single- and two-agent optima; [`baselines`]: the
//!   lawnmower sweep and the greedy nearest-target oracle;
//! - [`eval`]: evaluation of final policies;
//! - [`spec`]: the experiment spec and its validation; [`variants`]: one spec
//!   with a `sweep` field expanded into several; [`cost`]: what a spec can
//!   cost at most;
//! - [`experiment`]: runs in parallel and the thesis-style summary;
//! - [`rng`]: the generator whose state checkpoints store;
//! - [`signing`]: the signed byte string of a published policy.

pub mod baselines;
pub mod batch;
pub mod cost;
pub mod critic;
pub mod distribution;
pub mod env;
pub mod eval;
pub mod experiment;
pub mod fastmath;
pub mod generate;
pub mod gpomdp;
pub mod map;
pub mod optimal;
mod outer;
pub mod policy;
pub mod problem;
pub mod rng;
pub mod sensor;
pub mod signing;
pub mod situation;
pub mod spec;
pub mod train;
pub mod variants;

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
