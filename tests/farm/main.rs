//! The farm's HTTP API in process: each test runs its own coordinator on
//! 127.0.0.1:0 (and in-process workers where it needs them). One test
//! binary for all of them, so the server, client and TLS code they share
//! is compiled and linked once. Run one part with its module name, e.g.
//! `cargo test --test farm hardening:: -- --nocapture`.

#[path = "../farm_support/mod.rs"]
mod farm_support;

mod api;
mod hardening;
mod idle_slots;
mod observability;
mod openapi;
mod retention;
mod tls;
mod worker_stop;
