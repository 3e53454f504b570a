//! iceoryx2 plumbing shared by every process: nodes named after the instance, and each
//! service of DESIGN.md §4 as a publish-subscribe service paired with an event service of
//! the same name. Publishers notify after each send; event-driven subscribers wait on the
//! listener in a WaitSet with a deadline.
//!
//! The settings of each service live here, once: iceoryx2 refuses an opener whose
//! requirements exceed the creator's, so every process must ask for the same. All use safe
//! overflow (a full subscriber buffer drops its oldest sample, never blocks the publisher),
//! so a stalled monitor cannot slow the loop. Nodes and services use iceoryx2's standard
//! configuration lookup (`Config::global_config`), so the stock `iox2` tool sees them.

use anyhow::{anyhow, Result};
use iceoryx2::node::{NodeState, NodeView};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use shm_schema::{service, service_name, FrameHeader};
use std::fmt::Debug;

/// The service variant used everywhere: inter-process, shared memory.
pub type Svc = ipc::Service;

/// The same inter-process services with ports that may be shared by the threads of a
/// process (`Send + Sync`, guarded by a mutex inside iceoryx2). It differs from [`Svc`]
/// only in that in-process policy, so its ports talk to [`Svc`] ports of other processes.
pub type SvcThreads = ipc_threadsafe::Service;

/// Largest frame payload: the full VGA frame of the paper's camera (659 × 493).
pub const MAX_FRAME_BYTES: usize = 659 * 493;

/// Centre sets each vision instance keeps for a late subscriber (0.5 s at 1 kHz).
pub const CENTRES_HISTORY: usize = 512;

/// Queue and port limits of one service.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Spec {
    pub max_publishers: usize,
    pub max_subscribers: usize,
    /// Samples a subscriber holds before safe overflow drops the oldest.
    pub buffer: usize,
    /// Samples a late subscriber gets on connecting.
    pub history: usize,
}

/// The settings of a service suffix (see [`shm_schema::service`]).
pub fn spec(suffix: &str) -> Spec {
    let s = |max_publishers, max_subscribers, buffer, history| Spec {
        max_publishers,
        max_subscribers,
        buffer,
        history,
    };
    match suffix {
        // Two publishers: a restarted camera-proc may overlap its predecessor's node for a
        // moment. Four frames of buffer: vision takes the newest and counts the skipped.
        // Subscribers: the vision instances, twice as many at a swap's peak (up to 8), and
        // observers (monitors, recorders: `servo monitor`, `servo record`) beside them.
        service::FRAMES => s(2, 16, 4, 0),
        // Up to four vision instances, as many being swapped in, and restarts overlapping
        // their predecessors' nodes. Half a second of sets is kept
        // as history: a restarted control-proc follows the stage through the frames it
        // missed (from its last checkpoint); the same depth for a subscriber held off
        // the CPU.
        service::CENTRES => s(10, 16, CENTRES_HISTORY, CENTRES_HISTORY),
        // Every process at ~10 Hz; the supervisor drains every 50 ms.
        // Observers (monitors, recorders) read it beside servo.
        service::HEALTH => s(16, 8, 64, 0),
        // At 2 kHz of truth camera-proc reads two or three per frame.
        service::SIM_TRUTH => s(2, 8, 64, 0),
        service::FRAME_TRUTH => s(2, 8, 256, 0),
        // A frame's truth goes out before its packets; camera-proc matches it by block id.
        service::GIGE_TRUTH => s(2, 4, 64, 0),
        // 64 ms of commands: a drive (sim-proc) held off the CPU applies each at its time
        // when it runs again (with 4, a hold over 4 ms lost commands and braked the stage).
        service::MOTOR_COMMAND => s(2, 8, 64, 0),
        // 64 states: print-proc, servo and observers held off for up to 64 ms lose none.
        // Four publishers, as before the buffers were deepened: a restarted control-proc
        // or print-proc may overlap a predecessor whose node is not yet cleaned.
        service::CONTROL_STATE => s(4, 8, 64, 0),
        // 64 fires: the printhead (sim-proc) held off the CPU still takes every fire and
        // correction; 256 drops for servo.
        service::PRINT_FIRE => s(4, 8, 64, 0),
        service::SIM_LANDED => s(2, 8, 256, 0),
        // Commands keep the last one as history: a restarted process takes up the mode the
        // supervisor last asked for.
        service::CAMERA_CMD | service::VISION_CMD => s(4, 8, 8, 1),
        // The same for the active vision instance: a restarted control-proc or print-proc
        // takes the sets servo last named.
        service::VISION_ACTIVE => s(2, 8, 8, 1),
        // A restarted control-proc takes the rows to pass over again.
        service::PRINT_REQUEUE => s(2, 8, 8, 1),
        // Requests from clients (`servo swap-vision`); their replies, which a client
        // subscribes to before it sends.
        service::SERVO_REQUEST => s(8, 2, 8, 0),
        service::SERVO_REPLY => s(2, 8, 16, 0),
        _ => s(4, 8, 16, 0),
    }
}

/// A node `servo/<instance>/<name>` for an observer (a monitor, a recorder): as [`node`],
/// but it leaves dead nodes alone. Their cleanup takes each dead node's lock; a monitor at
/// idle priority starved while it held one would hold up servo's own cleanup of a child it
/// is restarting.
pub fn observer_node(instance: &str, name: &str) -> Result<Node<Svc>> {
    set_log_level_from_env_or(LogLevel::Error);
    let node_name = format!("servo/{instance}/{name}");
    NodeBuilder::new()
        .name(&NodeName::new(&node_name).map_err(|e| anyhow!("node name {node_name}: {e:?}"))?)
        .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
        .create::<Svc>()
        .map_err(|e| anyhow!("creating node {node_name}: {e:?}"))
}

/// A node `servo/<instance>/<name>` with iceoryx2's termination-signal handling (SIGINT and
/// SIGTERM end WaitSet loops cleanly), after removing the resources of dead nodes.
///
/// iceoryx2's own log goes to stderr from level Error (its warning that no config file was
/// found, and so the defaults are used, would otherwise open every process's output);
/// `IOX2_LOG_LEVEL` sets another level.
pub fn node(instance: &str, name: &str) -> Result<Node<Svc>> {
    node_of::<Svc>(instance, name)
}

/// [`node`] of another service variant: [`SvcThreads`] for ports shared by threads.
pub fn node_of<S: Service>(instance: &str, name: &str) -> Result<Node<S>> {
    set_log_level_from_env_or(LogLevel::Error);
    let node_name = format!("servo/{instance}/{name}");
    let node = NodeBuilder::new()
        .name(&NodeName::new(&node_name).map_err(|e| anyhow!("node name {node_name}: {e:?}"))?)
        .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
        .create::<S>()
        .map_err(|e| anyhow!("creating node {node_name}: {e:?}"))?;
    cleanup_dead_nodes();
    Ok(node)
}

/// Removes the shared-memory resources of nodes whose process died; returns how many.
pub fn cleanup_dead_nodes() -> usize {
    let mut dead = Vec::new();
    let _ = Node::<Svc>::list(Config::global_config(), |state| {
        if let NodeState::Dead(view) = state {
            dead.push(view);
        }
        CallbackProgression::Continue
    });
    dead.into_iter()
        .filter(|v| v.clone().try_remove_stale_resources().is_ok())
        .count()
}

/// Names of the live nodes of `instance` (`servo/<instance>/…`).
pub fn live_nodes(instance: &str) -> Vec<String> {
    let prefix = format!("servo/{instance}/");
    let mut names = Vec::new();
    let _ = Node::<Svc>::list(Config::global_config(), |state| {
        if let NodeState::Alive(view) = state {
            if let Some(d) = NodeView::details(&view) {
                let n = d.name().to_string();
                if n.starts_with(&prefix) {
                    names.push(n);
                }
            }
        }
        CallbackProgression::Continue
    });
    names
}

/// Names of the existing services of `instance`.
pub fn services_of(instance: &str) -> Vec<String> {
    let prefix = format!("servo/{instance}/");
    let mut names = Vec::new();
    let _ = <Svc as Service>::list(Config::global_config(), |s| {
        let n = s.static_details.name().to_string();
        if n.starts_with(&prefix) {
            names.push(n);
        }
        CallbackProgression::Continue
    });
    names
}

/// The types an existing publish-subscribe service `servo/<instance>/<suffix>` was created
/// with (its payload's, and its user header's where it has one): how a peer built with
/// another schema shows (each type is named `servo.<Type>.v<schema>`).
pub fn service_types(instance: &str, suffix: &str) -> Option<Vec<String>> {
    let name = service_name(instance, suffix);
    let mut types = None;
    let _ = <Svc as Service>::list(Config::global_config(), |s| {
        if s.static_details.name().to_string() != name {
            return CallbackProgression::Continue;
        }
        if let iceoryx2::service::static_config::messaging_pattern::MessagingPattern::PublishSubscribe(ps) =
            s.static_details.messaging_pattern()
        {
            let d = ps.message_type_details();
            let mut t = vec![d.payload.type_name().to_string()];
            let header = d.user_header.type_name().to_string();
            if header.starts_with("servo.") {
                t.push(header);
            }
            types = Some(t);
            return CallbackProgression::Stop;
        }
        CallbackProgression::Continue
    });
    types
}

/// Opening `suffix` failed (`why`): the error, naming the schema of the peer that made the
/// service when it is another than this build's.
fn refused(instance: &str, suffix: &str, why: &str) -> anyhow::Error {
    let ours = format!(".v{}", shm_schema::SCHEMA_VERSION);
    let theirs: Vec<String> = service_types(instance, suffix)
        .unwrap_or_default()
        .into_iter()
        .filter(|t| t.starts_with("servo.") && !t.ends_with(&ours))
        .collect();
    if theirs.is_empty() {
        return anyhow!("service {}: {why}", service_name(instance, suffix));
    }
    anyhow!(
        "service {}: {why}: it was made by a peer built with another schema ({}), this process speaks schema v{}",
        service_name(instance, suffix),
        theirs.join(", "),
        shm_schema::SCHEMA_VERSION
    )
}

fn iox_name(instance: &str, suffix: &str) -> Result<ServiceName> {
    let full = service_name(instance, suffix);
    ServiceName::new(&full).map_err(|e| anyhow!("service name {full}: {e:?}"))
}

/// The event service paired with the publish-subscribe service `suffix`.
pub fn event_service<S: Service>(
    node: &Node<S>,
    instance: &str,
    suffix: &str,
) -> Result<iceoryx2::service::port_factory::event::PortFactory<S>> {
    node.service_builder(&iox_name(instance, suffix)?)
        .event()
        .max_notifiers(16)
        .max_listeners(16)
        .max_nodes(32)
        .open_or_create()
        .map_err(|e| anyhow!("event service {}: {e:?}", service_name(instance, suffix)))
}

/// Publisher + notifier of a fixed-size message.
#[derive(Debug)]
pub struct Outlet<T: Debug + ZeroCopySend + Copy + 'static, S: Service = Svc> {
    publisher: Publisher<S, T, ()>,
    notifier: Notifier<S>,
}

/// Subscriber + listener of a fixed-size message.
#[derive(Debug)]
pub struct Inlet<T: Debug + ZeroCopySend + Copy + 'static, S: Service = Svc> {
    subscriber: Subscriber<S, T, ()>,
    listener: Listener<S>,
}

fn pubsub<T: Debug + ZeroCopySend + Copy + 'static, S: Service>(
    node: &Node<S>,
    instance: &str,
    suffix: &str,
) -> Result<iceoryx2::service::port_factory::publish_subscribe::PortFactory<S, T, ()>> {
    let sp = spec(suffix);
    node.service_builder(&iox_name(instance, suffix)?)
        .publish_subscribe::<T>()
        .enable_safe_overflow(true)
        .max_publishers(sp.max_publishers)
        .max_subscribers(sp.max_subscribers)
        .subscriber_max_buffer_size(sp.buffer)
        .history_size(sp.history)
        .max_nodes(32)
        .open_or_create()
        .map_err(|e| refused(instance, suffix, &format!("{e:?}")))
}

impl<T: Debug + ZeroCopySend + Copy + 'static, S: Service> Outlet<T, S> {
    pub fn new(node: &Node<S>, instance: &str, suffix: &str) -> Result<Self> {
        let publisher = pubsub::<T, S>(node, instance, suffix)?
            .publisher_builder()
            .create()
            .map_err(|e| anyhow!("publisher on {suffix}: {e:?}"))?;
        let notifier = event_service(node, instance, suffix)?
            .notifier_builder()
            .create()
            .map_err(|e| anyhow!("notifier on {suffix}: {e:?}"))?;
        Ok(Self { publisher, notifier })
    }

    /// Connects subscribers that joined since the last send and hands them the history
    /// (iceoryx2 does this on the publisher's side only: a sender of commands calls it
    /// now and then so that a restarted process gets the last command). Such samples come
    /// without an event.
    pub fn update_connections(&self) -> Result<()> {
        self.publisher
            .update_connections()
            .map_err(|e| anyhow!("updating connections: {e:?}"))
    }

    /// Sends a copy and wakes the listeners.
    pub fn send(&self, value: T) -> Result<()> {
        let sample = self.publisher.loan_uninit().map_err(|e| anyhow!("loan: {e:?}"))?;
        sample.write_payload(value).send().map_err(|e| anyhow!("send: {e:?}"))?;
        self.notifier.notify().map_err(|e| anyhow!("notify: {e:?}"))?;
        Ok(())
    }
}

impl<T: Debug + ZeroCopySend + Copy + 'static, S: Service> Inlet<T, S> {
    pub fn new(node: &Node<S>, instance: &str, suffix: &str) -> Result<Self> {
        let subscriber = pubsub::<T, S>(node, instance, suffix)?
            .subscriber_builder()
            .create()
            .map_err(|e| anyhow!("subscriber on {suffix}: {e:?}"))?;
        let listener = event_service(node, instance, suffix)?
            .listener_builder()
            .create()
            .map_err(|e| anyhow!("listener on {suffix}: {e:?}"))?;
        Ok(Self { subscriber, listener })
    }

    /// The listener to attach to a WaitSet.
    pub fn listener(&self) -> &Listener<S> {
        &self.listener
    }

    /// Consumes pending wake-ups (call after the WaitSet fired for this inlet).
    pub fn drain_events(&self) {
        let _ = self.listener.try_wait(|_| {});
    }

    /// Whether a message is waiting (false on error: the next `recv` reports it).
    pub fn has_samples(&self) -> bool {
        self.subscriber.has_samples().unwrap_or(false)
    }

    /// The next message, oldest first.
    pub fn recv(&self) -> Result<Option<T>> {
        Ok(self
            .subscriber
            .receive()
            .map_err(|e| anyhow!("receive: {e:?}"))?
            .map(|s| *s.payload()))
    }

    /// Every pending message in order into `f`; returns how many.
    pub fn drain(&self, mut f: impl FnMut(T)) -> Result<usize> {
        let mut n = 0;
        while let Some(v) = self.recv()? {
            f(v);
            n += 1;
        }
        Ok(n)
    }
}

/// Publisher + notifier of frames: `[u8]` with a [`FrameHeader`], loaned and written in
/// place.
#[derive(Debug)]
pub struct FrameOutlet<S: Service = Svc> {
    publisher: Publisher<S, [u8], FrameHeader>,
    notifier: Notifier<S>,
}

/// Subscriber + listener of frames.
#[derive(Debug)]
pub struct FrameInlet<S: Service = Svc> {
    subscriber: Subscriber<S, [u8], FrameHeader>,
    listener: Listener<S>,
}

/// A received frame, borrowed from shared memory until dropped.
pub type FrameSample<S = Svc> = iceoryx2::sample::Sample<S, [u8], FrameHeader>;
/// A loaned frame being written.
pub type FrameLoan<S = Svc> = iceoryx2::sample_mut::SampleMut<S, [u8], FrameHeader>;

/// A frame service: `[u8]` with a [`FrameHeader`] and the settings of `camera/frames`,
/// named `suffix` (`camera/frames` itself, or the benchmark's raw pair that must pay what
/// the frame hop pays).
pub fn frames_service<S: Service>(
    node: &Node<S>,
    instance: &str,
    suffix: &str,
) -> Result<iceoryx2::service::port_factory::publish_subscribe::PortFactory<S, [u8], FrameHeader>> {
    let sp = spec(service::FRAMES);
    node.service_builder(&iox_name(instance, suffix)?)
        .publish_subscribe::<[u8]>()
        .user_header::<FrameHeader>()
        .enable_safe_overflow(true)
        .max_publishers(sp.max_publishers)
        .max_subscribers(sp.max_subscribers)
        .subscriber_max_buffer_size(sp.buffer)
        .history_size(sp.history)
        .max_nodes(32)
        .open_or_create()
        .map_err(|e| refused(instance, suffix, &format!("{e:?}")))
}

impl<S: Service> FrameOutlet<S> {
    pub fn new(node: &Node<S>, instance: &str) -> Result<Self> {
        let publisher = frames_service(node, instance, service::FRAMES)?
            .publisher_builder()
            .initial_max_slice_len(MAX_FRAME_BYTES)
            .create()
            .map_err(|e| anyhow!("frame publisher: {e:?}"))?;
        let notifier = event_service(node, instance, service::FRAMES)?
            .notifier_builder()
            .create()
            .map_err(|e| anyhow!("frame notifier: {e:?}"))?;
        Ok(Self { publisher, notifier })
    }

    /// Loans `len` bytes of shared memory (zeroed) to render into.
    pub fn loan(&self, len: usize) -> Result<FrameLoan<S>> {
        self.publisher
            .loan_slice(len)
            .map_err(|e| anyhow!("frame loan of {len} bytes: {e:?}"))
    }

    /// Sends a written frame and wakes the listeners.
    pub fn send(&self, sample: FrameLoan<S>) -> Result<()> {
        sample.send().map_err(|e| anyhow!("frame send: {e:?}"))?;
        self.notifier.notify().map_err(|e| anyhow!("frame notify: {e:?}"))?;
        Ok(())
    }
}

impl<S: Service> FrameInlet<S> {
    pub fn new(node: &Node<S>, instance: &str) -> Result<Self> {
        let subscriber = frames_service(node, instance, service::FRAMES)?
            .subscriber_builder()
            .create()
            .map_err(|e| anyhow!("frame subscriber: {e:?}"))?;
        let listener = event_service(node, instance, service::FRAMES)?
            .listener_builder()
            .create()
            .map_err(|e| anyhow!("frame listener: {e:?}"))?;
        Ok(Self { subscriber, listener })
    }

    pub fn listener(&self) -> &Listener<S> {
        &self.listener
    }

    pub fn drain_events(&self) {
        let _ = self.listener.try_wait(|_| {});
    }

    /// The next frame, oldest first.
    pub fn recv(&self) -> Result<Option<FrameSample<S>>> {
        self.subscriber.receive().map_err(|e| anyhow!("frame receive: {e:?}"))
    }
}
