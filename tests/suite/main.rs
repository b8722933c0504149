//! The integration tests, one binary: each module is one area of the service
//! or engine, and `common` starts servers and stores for them. One binary
//! links the crate once instead of once per file.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

mod auth;
mod bounded;
mod channels;
mod cli;
mod cluster;
mod connections;
mod contract;
mod crash;
mod dashboard;
mod dbcopy;
mod distribution;
mod engine;
mod faults;
mod imitation;
mod limits;
mod paths;
mod ppo;
mod properties;
mod replication;
mod service;
mod signing;
mod spec;
mod store;
mod tls;
