//! The `health` heartbeat: every process publishes its counters and its processing-time
//! and input-latency percentiles about every 100 ms (DESIGN.md §4).

use crate::hist::Hist;
use crate::ipc::{Outlet, Svc};
use anyhow::Result;
use iceoryx2::node::Node;
use iceoryx2::service::Service;
use shm_schema::{process_state, service, Health};

/// Period of the heartbeat, ns.
pub const PERIOD_NS: u64 = 100_000_000;

/// A process's health record and its publisher.
#[derive(Debug)]
pub struct Reporter<S: Service = Svc> {
    outlet: Outlet<Health, S>,
    /// The record; the process updates the counters in place.
    pub health: Health,
    /// Per-item work time.
    pub processing: Hist,
    /// Input latency (see [`Health`] for what each process measures).
    pub latency: Hist,
    next_ns: u64,
}

impl<S: Service> Reporter<S> {
    pub fn new(node: &Node<S>, instance: &str, process: u8, instance_no: u32, core: i32) -> Result<Self> {
        let health = Health {
            pid: std::process::id(),
            instance: instance_no,
            process,
            state: process_state::STARTING,
            core,
            ..Default::default()
        };
        Ok(Self {
            outlet: Outlet::new(node, instance, service::HEALTH)?,
            health,
            processing: Hist::new(),
            latency: Hist::new(),
            next_ns: 0,
        })
    }

    /// Records an error: counted, kept as the last error, and published at once.
    pub fn error(&mut self, now_ns: u64, msg: &str) {
        self.health.errors += 1;
        self.health.set_error(msg);
        self.publish(now_ns);
    }

    /// Publishes when a period has passed since the last heartbeat.
    pub fn tick(&mut self, now_ns: u64) {
        if now_ns >= self.next_ns {
            self.publish(now_ns);
        }
    }

    /// Publishes now.
    pub fn publish(&mut self, now_ns: u64) {
        self.health.t_ns = now_ns;
        self.health.processing = self.processing.percentiles();
        self.health.latency = self.latency.percentiles();
        self.health.cpu_ns = crate::clock::process_cpu_ns();
        // A missing supervisor must not stop the process: health is best effort.
        let _ = self.outlet.send(self.health);
        self.next_ns = now_ns + PERIOD_NS;
    }

    pub fn set_state(&mut self, now_ns: u64, state: u8) {
        if self.health.state != state {
            self.health.state = state;
            self.publish(now_ns);
        }
    }
}
