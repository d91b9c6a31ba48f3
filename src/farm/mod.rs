//! The render farm (issue 3): a coordinator that splits jobs into work units
//! (tile x pass), leases them to pulling workers over HTTP and assembles
//! their exact integer results, so a farm's image equals a local render
//! byte for byte (DESIGN.md sections 3 and 4).
//!
//! # Layout
//!
//! - [`protocol`]: the JSON wire types shared by all sides.
//! - [`coordinator`]: the server: [`coordinator::run`], the router and its
//!   handlers, one module per caller (jobs, worker, status)
//!   ([`coordinator::api`]), with their one error type,
//!   [`coordinator::ApiError`] ([`coordinator::error`]), the in-memory
//!   scheduler of jobs, units, leases and workers
//!   ([`coordinator::scheduler`]), lease and worker ids that prove what
//!   they name under a key ([`coordinator::lease_id`]), the folding of a
//!   running job's stored units into its partial film
//!   ([`coordinator::fold`]), a job's recent render rate for its ETA
//!   ([`coordinator::rate`]), one submission at a time per
//!   `Idempotency-Key` ([`coordinator::key_locks`]), a deadline on sending
//!   a reply ([`coordinator::send_deadline`]), and the OpenAPI document
//!   ([`coordinator::openapi`]).
//! - [`store`]: durable jobs and completed units in SQLite, written in
//!   group-committed batches by one writer thread.
//! - [`worker`]: the pull loop: lease, fetch and cache the scene, render,
//!   heartbeat, send the result; releases its leases on shutdown.
//! - [`client`]: submit a job, follow it, fetch its image (the `submit`
//!   command).
//! - `body`: answers' bodies read within a byte limit and an idle time
//!   (worker and client).
//! - [`tls`]: HTTPS for the coordinator (certificate and key) and for
//!   workers and clients (a trusted CA file, or the system's roots).
//! - [`scene_io`]: parsing, content hash and building of submitted scenes.
//! - [`metrics`]: counters and histograms, and their Prometheus text
//!   (`GET /metrics`).
//! - [`scenes`]: the bundled `scenes/*.obj`, embedded at compile time
//!   (`GET /v1/scenes`).
//! - `dashboard/`: the web dashboard served at `/` (plain HTML, JS and CSS
//!   embedded with `include_str!`; no build step), routed by
//!   [`coordinator::dashboard`].

pub(crate) mod body;
pub mod client;
pub mod coordinator;
pub mod metrics;
pub mod protocol;
pub mod scene_io;
pub mod scenes;
pub mod store;
pub mod tls;
pub mod worker;

pub use scene_io::scene_hash;
