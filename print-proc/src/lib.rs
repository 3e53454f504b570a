//! print-proc's pure library: the fire scheduler ([`schedule`]) and the journal
//! ([`journal`]). No clocks: time is an argument; the journal is the only file it touches.

pub mod journal;
pub mod schedule;

pub use journal::{CupRecord, Entry, Journal};
pub use schedule::{fire_id, Action, PrintConfig, Reason, Scheduler, Tally};
