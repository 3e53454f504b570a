//! What the monitor shows, fed message by message (pure: no ports, no terminal).

use crate::tap::Msg;
use shm_schema::{
    drop_flags, process_kind, CentreSet, ControlState, CupState, FrameHeader, Health, VisionActive, MAX_CUPS,
};
use std::collections::{BTreeMap, VecDeque};

/// Samples each sparkline keeps.
pub const SPARK_LEN: usize = 400;
/// Control states folded into one sparkline sample (the largest of them): 10 ms at 1 kHz.
pub const STATES_PER_SAMPLE: usize = 10;
/// Centre sets kept to find the set of the frame on view.
const SETS_KEPT: usize = 64;

/// One process as its heartbeats show it.
#[derive(Debug, Clone)]
pub struct ProcView {
    pub health: Health,
    /// When its last heartbeat came, ns.
    pub seen_ns: u64,
    /// Items a second and CPU share between its last two heartbeats.
    pub rate_hz: f64,
    pub cpu: f64,
}

impl ProcView {
    pub fn name(&self) -> String {
        let h = &self.health;
        match h.process {
            process_kind::VISION => format!("vision-proc-{}", h.instance),
            k => process_kind::name(k).to_string(),
        }
    }
}

/// A cup drawn on the frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Mark {
    pub x_px: f32,
    pub y_px: f32,
    pub state: CupState,
}

/// The monitor's state.
#[derive(Debug, Clone)]
pub struct Model {
    pub instance: String,
    /// Processes by (kind, instance number).
    pub procs: BTreeMap<(u8, u32), ProcView>,
    /// The frame on view and when it came.
    pub frame: Option<(FrameHeader, Vec<u8>, u64)>,
    /// Its cups, from the active instance's set (else the other's), and which instance.
    pub marks: Vec<Mark>,
    pub marks_from: Option<u32>,
    sets: VecDeque<CentreSet>,
    pub active: VisionActive,
    pub control: Option<ControlState>,
    /// |reference − estimate| while servoing, µm, the largest of each STATES_PER_SAMPLE.
    pub tracking_um: VecDeque<f64>,
    tracking_acc: (usize, f64),
    /// |aim error| of each drop, µm.
    pub placement_um: VecDeque<f64>,
    pub drops: u64,
    pub doubles: u64,
    pub worst_drop_um: f64,
    /// Cups of the job (from the instance's configuration), when known.
    pub job_cups: Option<usize>,
    /// Frames taken by the monitor (it takes the latest few each round, not every one).
    pub frames_seen: u64,
    /// The camera's frames a second, from the frame numbers: (when, seq) a quarter of a
    /// second ago, and the rate over it.
    fps: (u64, u64, f64),
    /// Frozen: the frame, its cups and the sparklines stay; processes go on.
    pub paused: bool,
    /// The last thing the monitor did or was told (a save, a swap's reply).
    pub status: String,
    /// When the last message of any kind came, ns.
    pub last_message_ns: u64,
    /// How long each draw took.
    pub draws: servo_runtime::hist::Hist,
}

impl Model {
    pub fn new(instance: &str, job_cups: Option<usize>) -> Self {
        Self {
            instance: instance.to_string(),
            procs: BTreeMap::new(),
            frame: None,
            marks: Vec::new(),
            marks_from: None,
            sets: VecDeque::with_capacity(SETS_KEPT),
            active: VisionActive::default(),
            control: None,
            tracking_um: VecDeque::with_capacity(SPARK_LEN),
            tracking_acc: (0, 0.0),
            placement_um: VecDeque::with_capacity(SPARK_LEN),
            drops: 0,
            doubles: 0,
            worst_drop_um: 0.0,
            job_cups,
            frames_seen: 0,
            fps: (0, 0, 0.0),
            paused: false,
            status: String::new(),
            last_message_ns: 0,
            draws: servo_runtime::hist::Hist::new(),
        }
    }

    /// The camera's frames a second (over the last quarter second or so); None when no
    /// frame came for a second (the camera stopped, or full frames: they come every few
    /// frame numbers, not one a period).
    pub fn fps(&self, now_ns: u64) -> Option<f64> {
        let fresh = self
            .frame
            .as_ref()
            .is_some_and(|f| now_ns.saturating_sub(f.2) < 1_000_000_000);
        (fresh && self.fps.2 > 0.0).then_some(self.fps.2)
    }

    /// Cups printed, by print-proc's heartbeat.
    pub fn printed(&self) -> Option<u64> {
        self.procs
            .iter()
            .find(|((k, _), _)| *k == process_kind::PRINT)
            .map(|(_, p)| p.health.items)
    }

    pub fn on(&mut self, t_ns: u64, m: Msg<'_>) {
        self.last_message_ns = t_ns;
        match m {
            Msg::Frame(h, px) => self.on_frame(t_ns, h, px),
            Msg::Centres(s) => self.on_set(s),
            Msg::ControlState(s) => self.on_state(s),
            Msg::Health(h) => self.on_health(t_ns, h),
            Msg::Landed(d) => {
                self.drops += 1;
                if d.flags & drop_flags::DOUBLE != 0 {
                    self.doubles += 1;
                }
                let e = d.aim_error_um[0].hypot(d.aim_error_um[1]);
                self.worst_drop_um = self.worst_drop_um.max(e);
                if !self.paused {
                    push(&mut self.placement_um, e);
                }
            }
            Msg::VisionActive(a) => self.active = *a,
            _ => {}
        }
    }

    fn on_frame(&mut self, t_ns: u64, h: &FrameHeader, px: &[u8]) {
        self.frames_seen += 1;
        // Frame numbers count the camera's periods (ROI), so over a quarter second they give its
        // rate whichever frames the monitor took; full frames come every few numbers.
        let (t0, s0, _) = self.fps;
        if t0 == 0 || h.seq < s0 {
            self.fps = (h.t_exposure_ns, h.seq, 0.0);
        } else if h.t_exposure_ns >= t0 + 250_000_000 {
            let periods = (h.seq - s0) as f64;
            let f = if h.mode == shm_schema::FrameMode::Roi as u32 {
                periods / ((h.t_exposure_ns - t0) as f64 / 1e9)
            } else {
                0.0
            };
            self.fps = (h.t_exposure_ns, h.seq, f);
        }
        if self.paused {
            return;
        }
        match &mut self.frame {
            Some((fh, buf, t)) => {
                *fh = *h;
                buf.clear();
                buf.extend_from_slice(px);
                *t = t_ns;
            }
            None => self.frame = Some((*h, px.to_vec(), t_ns)),
        }
        self.marks.clear();
        self.marks_from = None;
        self.match_marks();
    }

    fn on_set(&mut self, s: &CentreSet) {
        if self.sets.len() == SETS_KEPT {
            self.sets.pop_front();
        }
        self.sets.push_back(*s);
        if !self.paused && self.frame.as_ref().is_some_and(|(h, _, _)| h.seq == s.seq) {
            self.match_marks();
        }
    }

    /// The cups of the frame on view: the set of the instance active for it, else any.
    fn match_marks(&mut self) {
        let Some((h, _, _)) = &self.frame else { return };
        let active = if h.seq >= self.active.from_frame {
            self.active.active
        } else {
            self.active.previous
        };
        let of_frame = || self.sets.iter().filter(|s| s.seq == h.seq);
        let Some(set) = of_frame().find(|s| s.instance == active).or_else(|| of_frame().next()) else {
            return;
        };
        if self.marks_from == Some(active) {
            return;
        }
        self.marks_from = Some(set.instance);
        self.marks = set
            .cups()
            .iter()
            .take(MAX_CUPS)
            .filter_map(|c| {
                Some(Mark {
                    x_px: c.x_px,
                    y_px: c.y_px,
                    state: CupState::from_u8(c.state)?,
                })
            })
            .collect();
    }

    fn on_state(&mut self, s: &ControlState) {
        self.control = Some(*s);
        if self.paused || s.mode != shm_schema::control_mode::SERVO {
            return;
        }
        let e = s.tracking_um[0].hypot(s.tracking_um[1]);
        let (n, worst) = &mut self.tracking_acc;
        *n += 1;
        *worst = worst.max(e);
        if *n >= STATES_PER_SAMPLE {
            let w = *worst;
            self.tracking_acc = (0, 0.0);
            push(&mut self.tracking_um, w);
        }
    }

    /// Forgets the processes silent for longer than `after_ns` (stopped by a swap, or
    /// replaced by a restart under another instance number).
    pub fn forget_silent(&mut self, now_ns: u64, after_ns: u64) {
        self.procs.retain(|_, p| now_ns.saturating_sub(p.seen_ns) <= after_ns);
    }

    fn on_health(&mut self, t_ns: u64, h: &Health) {
        let key = (h.process, h.instance);
        let (rate_hz, cpu) = match self.procs.get(&key) {
            // The same process: rates over the interval; a new pid starts over.
            Some(p) if p.health.pid == h.pid && h.t_ns > p.health.t_ns => {
                let dt = (h.t_ns - p.health.t_ns) as f64;
                (
                    h.items.saturating_sub(p.health.items) as f64 * 1e9 / dt,
                    h.cpu_ns.saturating_sub(p.health.cpu_ns) as f64 / dt,
                )
            }
            Some(p) if p.health.pid == h.pid => (p.rate_hz, p.cpu),
            _ => (0.0, 0.0),
        };
        self.procs.insert(
            key,
            ProcView {
                health: *h,
                seen_ns: t_ns,
                rate_hz,
                cpu,
            },
        );
    }
}

fn push(v: &mut VecDeque<f64>, x: f64) {
    if v.len() == SPARK_LEN {
        v.pop_front();
    }
    v.push_back(x);
}

#[cfg(test)]
mod tests {
    use super::*;
    use shm_schema::CupCentre;

    fn frame(seq: u64) -> FrameHeader {
        FrameHeader {
            seq,
            width: 4,
            height: 2,
            ..Default::default()
        }
    }

    fn set(seq: u64, instance: u32, x: f32, state: CupState) -> CentreSet {
        let mut s = CentreSet {
            seq,
            instance,
            ..Default::default()
        };
        s.push(CupCentre {
            x_px: x,
            y_px: 1.0,
            state: state as u8,
            ..Default::default()
        });
        s
    }

    #[test]
    fn the_frame_takes_the_active_instances_cups_whichever_comes_first() {
        let mut m = Model::new("t", Some(200));
        m.on(
            1,
            Msg::VisionActive(&VisionActive {
                seq: 1,
                from_frame: 10,
                active: 1,
                previous: 0,
            }),
        );
        m.on(2, Msg::Frame(&frame(12), &[0; 8]));
        m.on(3, Msg::Centres(&set(12, 0, 1.0, CupState::Measured)));
        assert_eq!(m.marks_from, Some(0), "the standby's until the active one's comes");
        m.on(4, Msg::Centres(&set(12, 1, 2.0, CupState::Filled)));
        assert_eq!(m.marks_from, Some(1));
        assert_eq!(m.marks[0].state, CupState::Filled);
        assert_eq!(m.marks[0].x_px, 2.0);
        // Paused, a new frame does not replace the one on view.
        m.paused = true;
        m.on(5, Msg::Frame(&frame(13), &[9; 8]));
        assert_eq!(m.frame.as_ref().map(|f| f.0.seq), Some(12));
        assert_eq!(m.frames_seen, 2);
    }

    #[test]
    fn rates_come_from_two_heartbeats_of_one_process() {
        let mut m = Model::new("t", None);
        let h = |t_ns, items, cpu_ns, pid| Health {
            t_ns,
            pid,
            process: process_kind::CAMERA,
            items,
            cpu_ns,
            ..Default::default()
        };
        m.on(1, Msg::Health(&h(1_000_000_000, 100, 0, 7)));
        m.on(2, Msg::Health(&h(1_100_000_000, 200, 20_000_000, 7)));
        let p = &m.procs[&(process_kind::CAMERA, 0)];
        assert!((p.rate_hz - 1000.0).abs() < 1e-6 && (p.cpu - 0.2).abs() < 1e-9);
        // A restart (another pid) starts over.
        m.on(3, Msg::Health(&h(1_200_000_000, 5, 0, 8)));
        assert_eq!(m.procs[&(process_kind::CAMERA, 0)].rate_hz, 0.0);
    }

    #[test]
    fn tracking_is_folded_to_the_worst_of_ten_states_while_servoing() {
        let mut m = Model::new("t", None);
        for k in 0..25 {
            let s = ControlState {
                mode: shm_schema::control_mode::SERVO,
                tracking_um: [if k == 3 { 4.0 } else { 1.0 }, 0.0],
                ..Default::default()
            };
            m.on(k, Msg::ControlState(&s));
        }
        assert_eq!(m.tracking_um.iter().copied().collect::<Vec<_>>(), vec![4.0, 1.0]);
    }
}
