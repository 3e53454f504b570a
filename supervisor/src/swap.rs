//! `servo swap-vision`: the vision instances replaced without stopping motion.
//!
//! The running `servo run` (see `run::swap`) starts as many new vision-proc instances as
//! run now, with the asked algorithm (or binary), and compares the new active one's centre
//! sets with the active instance's, frame by frame ([`Agreement`]). When enough frames
//! agree it names the new instance active on `vision/active` from a frame a few ahead
//! (control and print change their sets at that frame boundary, `servo_runtime::select`),
//! waits until control has used a frame past it, and stops the old instances. Any failure
//! before the switch (a new instance that does not start, disagrees, or runs out of time)
//! stops the new ones and leaves the old ones active: nothing changes for control.
//!
//! This module holds the comparison (pure) and the client: a [`ServoRequest`] on
//! `servo/request`, the [`ServoReply`]s on `servo/reply` printed as they come.

use anyhow::{anyhow, bail, Result};
use servo_runtime::clock::now_ns;
use servo_runtime::ipc::{self, Inlet, Outlet};
use shm_schema::{reply_state, request_kind, service, CentreSet, CupState, FrameMode, ServoReply, ServoRequest};
use std::collections::BTreeMap;
use std::time::Duration;

/// Share of the cups measured by either instance that both must measure (a cup at the
/// frame's edge one method still measures and the other refuses as cut: 8 of 200 frames,
/// one cup each, between edgefit and cog here).
pub const COVERAGE_MIN: f64 = 0.95;
/// Two centres this close are the same cup, px (a quarter of the smallest pitch in the
/// ROI, about 15 px: a larger difference is no centre method's but a wrong cup's).
const MATCH_PX: f64 = 4.0;
/// Frames of one instance kept while the other's set of the frame has not come.
const UNMATCHED_MAX: usize = 64;

/// What the comparison found so far.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Figures {
    /// Frames whose sets from both instances were compared.
    pub compared: u32,
    /// Of them, frames where the two measured other cups.
    pub differing: u32,
    /// Distance between the two instances' centres of the same cup: 99th percentile and
    /// largest, px.
    pub p99_px: f64,
    pub max_px: f64,
}

/// The verdict once enough frames have been compared.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Verdict {
    Agree(Figures),
    Disagree(Figures, &'static str),
}

/// The measured cups of a set (px); filled and rejected ones are no measurement.
pub fn measured(s: &CentreSet) -> Vec<(f64, f64)> {
    s.cups()
        .iter()
        .filter(|k| CupState::from_u8(k.state) == Some(CupState::Measured))
        .map(|k| (f64::from(k.x_px), f64::from(k.y_px)))
        .collect()
}

/// The new instance's sets against the active one's, frame by frame (ROI frames only).
#[derive(Debug)]
pub struct Agreement {
    frames: u32,
    tolerance_px: f64,
    active: BTreeMap<u64, CentreSet>,
    candidate: BTreeMap<u64, CentreSet>,
    distances: Vec<f64>,
    /// Cups both measured, and the larger count of the two, over the compared frames.
    cups_matched: u64,
    cups_either: u64,
    figures: Figures,
}

impl Agreement {
    /// `frames` to compare; 99 % of the cups must be within `tolerance_px`.
    pub fn new(frames: u32, tolerance_px: f64) -> Self {
        Self {
            frames: frames.max(1),
            tolerance_px,
            active: BTreeMap::new(),
            candidate: BTreeMap::new(),
            distances: Vec::with_capacity(frames as usize * 9),
            cups_matched: 0,
            cups_either: 0,
            figures: Figures::default(),
        }
    }

    /// A set of the active instance (`from_active`) or of the candidate.
    pub fn offer(&mut self, set: &CentreSet, from_active: bool) {
        if set.mode != FrameMode::Roi as u8 || self.figures.compared >= self.frames {
            return;
        }
        let (mine, other) = if from_active {
            (&mut self.active, &mut self.candidate)
        } else {
            (&mut self.candidate, &mut self.active)
        };
        let Some(partner) = other.remove(&set.seq) else {
            mine.insert(set.seq, *set);
            while mine.len() > UNMATCHED_MAX {
                mine.pop_first();
            }
            return;
        };
        let (a, c) = if from_active { (*set, partner) } else { (partner, *set) };
        self.compare(&a, &c);
    }

    fn compare(&mut self, a: &CentreSet, c: &CentreSet) {
        let (ma, mc) = (measured(a), measured(c));
        // Each cup with the other's nearest (the grid cells of a frame are numbered from
        // its measured cups, so one cup more at an edge renumbers them).
        let mut same = ma.len() == mc.len();
        let mut matched = 0u64;
        for &(x, y) in &ma {
            let d = mc
                .iter()
                .map(|&(u, v)| (x - u).hypot(y - v))
                .fold(f64::INFINITY, f64::min);
            if d <= MATCH_PX {
                self.distances.push(d);
                matched += 1;
            } else {
                same = false;
            }
        }
        self.cups_matched += matched;
        self.cups_either += ma.len().max(mc.len()) as u64;
        self.figures.compared += 1;
        if !same {
            self.figures.differing += 1;
        }
    }

    /// The figures so far.
    pub fn figures(&self) -> Figures {
        let mut f = self.figures;
        if !self.distances.is_empty() {
            let mut d = self.distances.clone();
            d.sort_by(f64::total_cmp);
            let k = ((d.len() as f64 * 0.99).ceil() as usize).clamp(1, d.len()) - 1;
            f.p99_px = d[k];
            f.max_px = d[d.len() - 1];
        }
        f
    }

    /// None until `frames` frames are compared.
    pub fn verdict(&self) -> Option<Verdict> {
        if self.figures.compared < self.frames {
            return None;
        }
        let f = self.figures();
        Some(if self.distances.is_empty() {
            Verdict::Disagree(f, "no cup was measured by both")
        } else if (self.cups_matched as f64) < COVERAGE_MIN * self.cups_either as f64 {
            Verdict::Disagree(f, "the two measure other cups")
        } else if f.p99_px > self.tolerance_px {
            Verdict::Disagree(f, "their centres of the same cups are too far apart")
        } else {
            Verdict::Agree(f)
        })
    }
}

/// What `servo swap-vision` asks for.
#[derive(Debug, Clone, Default)]
pub struct SwapArgs {
    pub algorithm: Option<u8>,
    pub binary: Option<String>,
    pub frames: Option<u32>,
    pub tolerance_px: Option<f64>,
    /// How long to wait for the end, s.
    pub timeout_s: f64,
}

/// Sends the request to the instance's `servo run` and prints its replies until the last
/// (`print` each as it comes). Returns the last reply.
pub fn request(instance: &str, args: &SwapArgs, mut print: impl FnMut(&ServoReply)) -> Result<ServoReply> {
    let node = ipc::node(instance, &format!("swap-vision-{}", std::process::id()))?;
    let servo_node = format!("servo/{instance}/servo");
    if !ipc::live_nodes(instance).contains(&servo_node) {
        bail!("no `servo run` of instance {instance} is running");
    }
    // Subscribed before the request goes: no reply is missed.
    let replies = Inlet::<ServoReply>::new(&node, instance, service::SERVO_REPLY)?;
    let requests = Outlet::<ServoRequest>::new(&node, instance, service::SERVO_REQUEST)?;
    let mut req = ServoRequest {
        id: now_ns() ^ (u64::from(std::process::id()) << 40),
        kind: request_kind::SWAP_VISION,
        algorithm: args.algorithm.unwrap_or(0xff),
        frames: args.frames.unwrap_or(0),
        tolerance_px: args.tolerance_px.unwrap_or(0.0) as f32,
        ..Default::default()
    };
    if let Some(b) = &args.binary {
        if !req.set_binary(b) {
            bail!("--binary {b}: longer than {} bytes", shm_schema::TEXT_LEN - 1);
        }
    }
    let end = now_ns() + (args.timeout_s * 1e9) as u64;
    let mut accepted = false;
    let mut next_send = 0u64;
    let mut next_alive = now_ns() + 500_000_000;
    loop {
        let now = now_ns();
        if !accepted && now >= next_send {
            // Until servo has answered: the first send may come before servo's subscriber
            // is connected to this publisher. servo answers each id once.
            req.t_sent_ns = now;
            requests.update_connections()?;
            requests.send(req)?;
            next_send = now + 200_000_000;
        }
        while let Some(r) = replies.recv()? {
            if r.request_id != req.id {
                continue;
            }
            accepted = true;
            print(&r);
            if reply_state::is_final(r.state) {
                return Ok(r);
            }
        }
        if now >= next_alive {
            if !ipc::live_nodes(instance).contains(&servo_node) {
                bail!("the `servo run` of instance {instance} ended");
            }
            next_alive = now + 500_000_000;
        }
        if now >= end {
            return Err(anyhow!(
                "no {} from servo within {} s",
                if accepted { "end of the swap" } else { "answer" },
                args.timeout_s
            ));
        }
        match node.wait(Duration::from_millis(10)) {
            Ok(()) => {}
            Err(_) => bail!("interrupted"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shm_schema::CupCentre;

    fn set(seq: u64, shift: f32, cells: &[(u8, u8)]) -> CentreSet {
        let mut s = CentreSet {
            seq,
            mode: FrameMode::Roi as u8,
            ..Default::default()
        };
        for &(row, col) in cells {
            s.push(CupCentre {
                x_px: 20.0 + 44.0 * f32::from(col) + shift,
                y_px: 8.0 + 15.0 * f32::from(row),
                state: CupState::Measured as u8,
                row,
                col,
                ..Default::default()
            });
        }
        s
    }

    const NINE: [(u8, u8); 9] = [(0, 0), (0, 1), (0, 2), (1, 0), (1, 1), (1, 2), (2, 0), (2, 1), (2, 2)];

    #[test]
    fn sets_of_the_same_frames_agree_within_the_tolerance_in_any_arrival_order() {
        let mut a = Agreement::new(50, 0.5);
        for seq in 1..=60u64 {
            let shift = if seq % 10 == 0 { 0.4 } else { 0.1 };
            // The candidate's set comes first on odd frames.
            if seq % 2 == 1 {
                a.offer(&set(seq, shift, &NINE), false);
                a.offer(&set(seq, 0.0, &NINE), true);
            } else {
                a.offer(&set(seq, 0.0, &NINE), true);
                a.offer(&set(seq, shift, &NINE), false);
            }
            if seq < 50 {
                assert_eq!(a.verdict(), None);
            }
        }
        let Some(Verdict::Agree(f)) = a.verdict() else {
            panic!("{:?}", a.verdict());
        };
        assert_eq!((f.compared, f.differing), (50, 0));
        assert!((f.max_px - 0.4).abs() < 1e-5, "{f:?}");
        assert!((f.p99_px - 0.4).abs() < 1e-5, "{f:?}");
    }

    #[test]
    fn a_method_off_by_a_pixel_or_measuring_other_cups_disagrees() {
        let mut off = Agreement::new(20, 0.5);
        let mut other = Agreement::new(20, 0.5);
        for seq in 1..=20u64 {
            off.offer(&set(seq, 0.0, &NINE), true);
            off.offer(&set(seq, 1.0, &NINE), false);
            other.offer(&set(seq, 0.0, &NINE), true);
            other.offer(&set(seq, 0.0, &NINE[..6]), false);
        }
        assert!(matches!(off.verdict(), Some(Verdict::Disagree(f, _)) if f.differing == 0 && f.p99_px > 0.9));
        assert!(matches!(other.verdict(), Some(Verdict::Disagree(f, _)) if f.differing == 20));
        // A cup more at an edge in one frame of twenty: still the same cups.
        let mut edge = Agreement::new(20, 0.5);
        for seq in 1..=20u64 {
            edge.offer(&set(seq, 0.0, &NINE), true);
            let cups = if seq == 7 { &NINE[..8] } else { &NINE[..] };
            edge.offer(&set(seq, 0.2, cups), false);
        }
        assert!(matches!(edge.verdict(), Some(Verdict::Agree(f)) if f.differing == 1));
    }

    #[test]
    fn frames_only_one_instance_measured_and_full_frames_are_not_compared() {
        let mut a = Agreement::new(5, 0.5);
        for seq in 1..=200u64 {
            a.offer(&set(seq, 0.0, &NINE), true);
        }
        let mut vga = set(500, 0.0, &NINE);
        vga.mode = FrameMode::Vga as u8;
        a.offer(&vga, true);
        a.offer(&vga, false);
        assert_eq!(a.figures().compared, 0);
        // Only the latest frames wait for a partner.
        a.offer(&set(100, 0.0, &NINE), false);
        assert_eq!(a.figures().compared, 0);
        a.offer(&set(190, 0.0, &NINE), false);
        assert_eq!(a.figures().compared, 1);
    }
}
