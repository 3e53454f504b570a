//! Read-only subscribers on a running instance: what `servo monitor`, `servo record` and
//! the monitor benchmark attach with.
//!
//! An observer's node is `servo/<instance>/observer/<what>-<pid>`: `servo run` does not
//! count it as its own when it checks what its children left behind. Every port is a plain
//! subscriber of the instance's services with their settings (`servo_runtime::ipc::spec`),
//! so safe overflow holds: an observer that stops reading loses its oldest samples and
//! never holds a publisher up. Frames are copied out of shared memory at once (a sample is
//! never kept borrowed).

use anyhow::{anyhow, Result};
use iceoryx2::port::listener::Listener;
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;
use servo_runtime::ipc::{self, FrameInlet, Inlet, Svc};
use servo_runtime::now_ns;
use servo_runtime::recording::Kind;
use shm_schema::{
    service, CameraCommand, CentreSet, ControlState, DropReport, FireCommand, FrameHeader, Health, MotorCommand,
    PrintRequeue, StageTruth, ViewTruth, VisionActive, VisionCommand,
};
use std::time::Duration;

/// The node name prefix of observers within an instance.
pub const OBSERVER: &str = "observer/";

/// One message taken from the instance.
#[derive(Debug, Clone, Copy)]
pub enum Msg<'a> {
    Frame(&'a FrameHeader, &'a [u8]),
    Centres(&'a CentreSet),
    ControlState(&'a ControlState),
    Health(&'a Health),
    FrameTruth(&'a ViewTruth),
    StageTruth(&'a StageTruth),
    Motor(&'a MotorCommand),
    Fire(&'a FireCommand),
    Landed(&'a DropReport),
    CameraCommand(&'a CameraCommand),
    VisionActive(&'a VisionActive),
    VisionCommand(&'a VisionCommand),
    Requeue(&'a PrintRequeue),
}

impl Msg<'_> {
    pub fn kind(&self) -> Kind {
        match self {
            Msg::Frame(..) => Kind::Frame,
            Msg::Centres(_) => Kind::Centres,
            Msg::ControlState(_) => Kind::ControlState,
            Msg::Health(_) => Kind::Health,
            Msg::FrameTruth(_) => Kind::FrameTruth,
            Msg::StageTruth(_) => Kind::StageTruth,
            Msg::Motor(_) => Kind::MotorCommand,
            Msg::Fire(_) => Kind::Fire,
            Msg::Landed(_) => Kind::Landed,
            Msg::CameraCommand(_) => Kind::CameraCommand,
            Msg::VisionActive(_) => Kind::VisionActive,
            Msg::VisionCommand(_) => Kind::VisionCommand,
            Msg::Requeue(_) => Kind::PrintRequeue,
        }
    }
}

/// Which services to take.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scope {
    /// What the monitor shows: frames, centres, control's states, health, the frames'
    /// truth, the drops and the active vision instance.
    Monitor,
    /// Every service of DESIGN.md §4 but the supervisor's requests and replies.
    Everything,
    /// Control's states and the heartbeats (and the centres): what the monitor benchmark
    /// measures the loop on.
    Loop,
}

/// The subscribers of one observer.
#[derive(Debug)]
pub struct Tap {
    pub node: Node<Svc>,
    pub instance: String,
    frames: Option<FrameInlet>,
    centres: Inlet<CentreSet>,
    states: Option<Inlet<ControlState>>,
    health: Option<Inlet<Health>>,
    frame_truth: Option<Inlet<ViewTruth>>,
    landed: Option<Inlet<DropReport>>,
    active: Option<Inlet<VisionActive>>,
    stage: Option<Inlet<StageTruth>>,
    motor: Option<Inlet<MotorCommand>>,
    fire: Option<Inlet<FireCommand>>,
    camera_cmd: Option<Inlet<CameraCommand>>,
    vision_cmd: Option<Inlet<VisionCommand>>,
    requeue: Option<Inlet<PrintRequeue>>,
    waitset: WaitSet<Svc>,
    /// Pixels of the frame being handed out (frames are copied out of shared memory).
    pixels: Vec<u8>,
}

impl Tap {
    /// Attaches to `instance` as `observer/<what>-<pid>`.
    pub fn open(instance: &str, what: &str, scope: Scope) -> Result<Self> {
        let node = ipc::observer_node(instance, &format!("{OBSERVER}{what}-{}", std::process::id()))?;
        let some = |on: bool| on || scope == Scope::Everything;
        let monitor = scope != Scope::Loop;
        macro_rules! inlet {
            ($on:expr, $svc:expr) => {
                if some($on) {
                    Some(Inlet::new(&node, instance, $svc)?)
                } else {
                    None
                }
            };
        }
        let frames = if monitor {
            Some(FrameInlet::new(&node, instance)?)
        } else {
            None
        };
        let centres = Inlet::new(&node, instance, service::CENTRES)?;
        let states = inlet!(true, service::CONTROL_STATE);
        let health = inlet!(true, service::HEALTH);
        let frame_truth = inlet!(monitor, service::FRAME_TRUTH);
        let landed = inlet!(monitor, service::SIM_LANDED);
        let active = inlet!(monitor, service::VISION_ACTIVE);
        let stage = inlet!(false, service::SIM_TRUTH);
        let motor = inlet!(false, service::MOTOR_COMMAND);
        let fire = inlet!(false, service::PRINT_FIRE);
        let camera_cmd = inlet!(false, service::CAMERA_CMD);
        let vision_cmd = inlet!(false, service::VISION_CMD);
        let requeue = inlet!(false, service::PRINT_REQUEUE);
        let waitset = WaitSetBuilder::new()
            .create::<Svc>()
            .map_err(|e| anyhow!("creating the WaitSet: {e:?}"))?;
        Ok(Self {
            node,
            instance: instance.to_string(),
            frames,
            centres,
            states,
            health,
            frame_truth,
            landed,
            active,
            stage,
            motor,
            fire,
            camera_cmd,
            vision_cmd,
            requeue,
            waitset,
            pixels: Vec::new(),
        })
    }

    /// Waits up to `timeout` for a frame or a centre set; false once SIGINT or SIGTERM
    /// asked the process to end.
    pub fn wait(&self, timeout: Duration) -> Result<bool> {
        let mut listeners: Vec<&Listener<Svc>> = vec![self.centres.listener()];
        listeners.extend(self.frames.as_ref().map(|f| f.listener()));
        let guards = listeners
            .iter()
            .map(|l| self.waitset.attach_notification(*l))
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| anyhow!("attaching a listener: {e:?}"))?;
        let r = self
            .waitset
            .wait_and_process_once_with_timeout(|_| CallbackProgression::Continue, timeout)
            .map_err(|e| anyhow!("WaitSet: {e:?}"))?;
        drop(guards);
        if let Some(f) = &self.frames {
            f.drain_events();
        }
        self.centres.drain_events();
        Ok(r != WaitSetRunResult::TerminationRequest && self.node.wait(Duration::ZERO).is_ok())
    }

    /// Sleeps `timeout` (woken early only by a signal); false once SIGINT or SIGTERM asked
    /// the process to end. For an observer that only needs the latest of each service
    /// (the monitor): it wakes 50 times a second instead of with every frame and set.
    pub fn sleep(&self, timeout: Duration) -> bool {
        self.node.wait(timeout).is_ok()
    }

    /// Every pending message into `f` with when it was taken (CLOCK_MONOTONIC ns), frames
    /// first, then each service's in order; returns how many.
    pub fn poll(&mut self, mut f: impl FnMut(u64, Msg<'_>)) -> Result<usize> {
        let mut n = 0;
        while let Some(sample) = match &self.frames {
            Some(f) => f.recv()?,
            None => None,
        } {
            let t = now_ns();
            let header = *sample.user_header();
            self.pixels.clear();
            self.pixels.extend_from_slice(sample.payload());
            drop(sample);
            f(t, Msg::Frame(&header, &self.pixels));
            n += 1;
        }
        macro_rules! take {
            ($inlet:expr, $variant:ident) => {
                n += $inlet.drain(|m| f(now_ns(), Msg::$variant(&m)))?;
            };
            (opt $inlet:expr, $variant:ident) => {
                if let Some(i) = &$inlet {
                    take!(i, $variant);
                }
            };
        }
        take!(self.centres, Centres);
        take!(opt self.states, ControlState);
        take!(opt self.health, Health);
        take!(opt self.frame_truth, FrameTruth);
        take!(opt self.landed, Landed);
        take!(opt self.active, VisionActive);
        take!(opt self.stage, StageTruth);
        take!(opt self.motor, Motor);
        take!(opt self.fire, Fire);
        take!(opt self.camera_cmd, CameraCommand);
        take!(opt self.vision_cmd, VisionCommand);
        take!(opt self.requeue, Requeue);
        Ok(n)
    }
}

/// Whether an observer may hold the service `servo/<instance>/<suffix>` open (it
/// subscribes to every service a recording takes).
pub fn observed(service_name: &str, instance: &str) -> bool {
    service_name
        .strip_prefix(&format!("servo/{instance}/"))
        .is_some_and(|suffix| Kind::ALL.iter().any(|k| k.service() == suffix))
}

/// Whether a node name (`servo/<instance>/…`) is an observer's.
pub fn is_observer(node_name: &str, instance: &str) -> bool {
    node_name
        .strip_prefix(&format!("servo/{instance}/"))
        .is_some_and(|rest| rest.starts_with(OBSERVER))
}
