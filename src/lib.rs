//! sweep: trains cooperative search policies for robot teams with the
//! policy-gradient methods of D. Martin's thesis (GPOMDP estimates inside
//! CONJPOMDP conjugate-gradient search) and serves the result.
//!
//! - [`engine`]: the numerical engine (no async, no I/O), embeddable on a robot;
//! - [`service`]: `sweep serve`, the REST + gRPC job server;
//! - [`reproduce`]: the thesis's tables;
//! - [`cli`]: the `sweep` command line.

pub mod beyond;
pub mod cli;
pub mod engine;
pub mod reproduce;
pub mod service;
