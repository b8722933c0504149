//! sweep: trains cooperative search policies for robot teams with the
//! policy-gradient methods of D. Martin's thesis (GPOMDP estimates inside
//! CONJPOMDP conjugate-gradient search) and serves the result.
//!
//! - [`engine`]: the numerical engine (no async, no I/O), embeddable on a robot;
//! - [`service`]: `sweep serve`, the REST + gRPC job server;
//! - [`studies`]: the thesis's tables reproduced, and the results beyond them;
//! - [`cli`]: the `sweep` command line.

pub mod cli;
pub mod engine;
pub mod service;
pub mod studies;
