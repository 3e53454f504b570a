//! What every servo process shares, kept out of the pure algorithm crates (DESIGN.md §2:
//! algorithm code never touches iceoryx2, clocks or the file system):
//!
//! - [`clock`]: `CLOCK_MONOTONIC` nanoseconds and absolute-time sleeps;
//! - [`rt`]: core pinning, `SCHED_FIFO` and `mlockall`, each falling back with one warning;
//! - [`ipc`]: iceoryx2 nodes and the publish-subscribe + event channel pairs of every
//!   service, with the settings all openers must agree on (safe overflow everywhere);
//! - [`hist`]: latency histograms (hdrhistogram) and their percentiles;
//! - [`health`]: the `health` heartbeat every process publishes;
//! - [`config`]: the machine's TOML configuration, shared by `servo` and its children;
//! - [`sim_io`]: the simulation's messages to the `sim` crate's types;
//! - [`checkpoint`]: a process's last state in a mapped file, for the one taking over.
//! - [`recording`]: frames and messages of a run in one file, for replay.

pub mod checkpoint;
pub mod clock;
pub mod config;
pub mod health;
pub mod hist;
pub mod ipc;
pub mod recording;
pub mod rt;
pub mod select;
pub mod sim_io;

pub use clock::{now_ns, sleep_until_ns};
pub use config::Config;
