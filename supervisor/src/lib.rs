//! `servo`, the supervisor of the servo machine (DESIGN.md §2): starts the processes of an
//! instance in order, watches them on `health`, measures the chain on `vision/centres`
//! against the simulator's frame truth, stops everything in order and reports.
//!
//! - [`rundir`]: the run directory of an instance and its lock (one run per instance);
//! - [`children`]: starting, watching and stopping the child processes;
//! - [`collect`]: the pure measurements (hops, lost frames, vision error);
//! - [`run`]: `servo run`, the phases and the loop;
//! - [`status`]: `status.json` and `servo status`;
//! - [`summary`]: the report and its JSON schema;
//! - [`bench`]: `servo bench pipeline` and its raw iceoryx2 pair;
//! - [`bench_monitor`]: `servo bench monitor`, the loop watched, unwatched and stalled;
//! - [`tap`]: read-only subscribers on a running instance (monitor, recorder);
//! - [`monitor`]: `servo monitor`, the terminal view of a running instance;
//! - [`record`]: `servo record`, an instance's frames and messages into one file;
//! - [`compare`]: `servo compare`, two algorithms on one recording side by side.

pub mod bench;
pub mod bench_monitor;
pub mod children;
pub mod clocks;
pub mod collect;
pub mod compare;
pub mod lockstep;
pub mod monitor;
pub mod plots;
pub mod record;
pub mod restart;
pub mod run;
pub mod rundir;
pub mod status;
pub mod summary;
pub mod swap;
pub mod tap;
