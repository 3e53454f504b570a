//! Between the simulation's messages (shm-schema) and the `sim` crate's own types, for
//! sim-proc and `servo lockstep` alike.

use shm_schema::{fire_flags, FireCommand};
use sim::printhead::Order;

/// A fire command as the simulated printhead takes it.
pub fn printhead_order(f: &FireCommand) -> Order {
    Order {
        fire_id: f.fire_id,
        row: f.row,
        col: f.col,
        t_fire_ns: f.t_fire_ns,
        revision: f.revision,
        cancel: f.flags & fire_flags::CANCEL != 0,
    }
}
