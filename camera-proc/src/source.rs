//! Frame sources behind one trait (DESIGN.md §2): `sim` renders the simulated substrate at
//! the stage's true position; `aravis` (GigE Vision) and `replay` come with their issues.

use crate::truth::TruthHistory;
use shm_schema::{FrameMode, TrueCup, ViewTruth, MAX_CUPS};
use sim::{FastNormal, FrameTruth, LiveRenderer, LiveScene, Rng, Scene, View, VGA_HEIGHT, VGA_WIDTH};

/// The window a frame covers on the sensor.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Window {
    pub mode: FrameMode,
    pub width: u32,
    pub height: u32,
    /// Origin on the sensor, px.
    pub offset_x: i32,
    pub offset_y: i32,
}

impl Window {
    /// The full sensor.
    pub fn full() -> Self {
        Self {
            mode: FrameMode::Vga,
            width: VGA_WIDTH as u32,
            height: VGA_HEIGHT as u32,
            offset_x: 0,
            offset_y: 0,
        }
    }

    pub fn bytes(&self) -> usize {
        self.width as usize * self.height as usize
    }
}

/// One exposure, CLOCK_MONOTONIC ns.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Exposure {
    pub seq: u64,
    pub t_start_ns: u64,
    pub t_mid_ns: u64,
    pub t_end_ns: u64,
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SourceError {
    #[error("no stage truth yet (is sim-proc running?)")]
    NoTruth,
    #[error("buffer of {got} bytes for a {width}×{height} frame")]
    Buffer { got: usize, width: u32, height: u32 },
}

/// A camera: fills a frame buffer for an exposure of a window.
pub trait FrameSource {
    /// Writes the frame (`width × height` bytes, row-major) into `out`; the simulation also
    /// returns the frame's truth.
    fn capture(
        &mut self,
        window: &Window,
        exposure: &Exposure,
        out: &mut [u8],
    ) -> Result<Option<ViewTruth>, SourceError>;
}

/// The sensor's centre in sensor pixels: the image point of the view position.
pub const SENSOR_CENTRE_PX: [f64; 2] = [(VGA_WIDTH as f64 - 1.0) / 2.0, (VGA_HEIGHT as f64 - 1.0) / 2.0];

/// The `sim` source: renders `scene` at the stage's true position, with the live renderer
/// (the offline renderer's model, fast enough for 1 kHz, no allocation once warm).
pub struct SimSource {
    scene: LiveScene,
    um_per_px: f64,
    angle_rad: f64,
    renderer: LiveRenderer,
    noise: FastNormal,
    frame_truth: FrameTruth,
    /// Indices of `frame_truth.cups`, sorted by distance from the frame centre.
    order: Vec<usize>,
    /// Stage states from `sim/truth`, fed by the process.
    pub truth: TruthHistory,
}

impl SimSource {
    pub fn new(scene: Scene, angle_rad: f64, noise_seed: u64) -> Self {
        Self {
            um_per_px: scene.optics.um_per_px,
            scene: LiveScene::new(scene),
            angle_rad,
            renderer: LiveRenderer::new(),
            noise: FastNormal::from_rng(Rng::new(noise_seed).fork(7)),
            frame_truth: FrameTruth {
                width: 0,
                height: 0,
                sigma_px: 0.0,
                angle_rad: 0.0,
                polarity: String::new(),
                contrast: 0.0,
                cups: Vec::new(),
            },
            order: Vec::new(),
            truth: TruthHistory::new(),
        }
    }

    /// The renderer's view of an exposure: the substrate point under the image centre at
    /// mid-exposure, and the substrate's image motion over the exposure.
    ///
    /// The stage position p is the camera's position over the substrate in the stage's
    /// axes, with which the camera is aligned; the substrate lies on the chuck rotated by
    /// the angle a. So the point under the image centre is R(−a)·p, and the stage moving
    /// +x moves the substrate's image by −x, whatever the rotation.
    pub fn view(&self, window: &Window, exposure: &Exposure) -> Result<View, SourceError> {
        let at = |t| self.truth.position_at(t).ok_or(SourceError::NoTruth);
        let (mid, a, b) = (at(exposure.t_mid_ns)?, at(exposure.t_start_ns)?, at(exposure.t_end_ns)?);
        let k = self.um_per_px;
        let (sa, ca) = self.angle_rad.sin_cos();
        let d = [(b[0] - a[0]) / k, (b[1] - a[1]) / k];
        Ok(View {
            centre_um: [ca * mid[0] + sa * mid[1], -sa * mid[0] + ca * mid[1]],
            at_px: Some([
                SENSOR_CENTRE_PX[0] - window.offset_x as f64,
                SENSOR_CENTRE_PX[1] - window.offset_y as f64,
            ]),
            angle_rad: self.angle_rad,
            motion_px: [-d[0], -d[1]],
        })
    }
}

impl FrameSource for SimSource {
    fn capture(
        &mut self,
        window: &Window,
        exposure: &Exposure,
        out: &mut [u8],
    ) -> Result<Option<ViewTruth>, SourceError> {
        if out.len() != window.bytes() {
            return Err(SourceError::Buffer {
                got: out.len(),
                width: window.width,
                height: window.height,
            });
        }
        let view = self.view(window, exposure)?;
        let (w, h) = (window.width as usize, window.height as usize);
        self.renderer
            .render_into(&self.scene, &view, w, h, &mut self.noise, out, &mut self.frame_truth);
        let truth = &self.frame_truth;
        let mut vt = ViewTruth {
            seq: exposure.seq,
            t_exposure_ns: exposure.t_mid_ns,
            view_um: view.centre_um,
            motion_px: view.motion_px.map(|m| m as f32),
            angle_rad: view.angle_rad as f32,
            mode: window.mode as u8,
            ..Default::default()
        };
        // The cups nearest the frame's centre (all nine of a ROI, and their neighbours
        // cut by its edges).
        let (cx, cy) = ((w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0);
        self.order.clear();
        self.order.extend(0..truth.cups.len());
        let dist = |c: &sim::CupTruth| (c.x - cx).hypot(c.y - cy);
        self.order
            .sort_unstable_by(|&p, &q| dist(&truth.cups[p]).total_cmp(&dist(&truth.cups[q])));
        for (i, c) in self.order.iter().map(|&j| &truth.cups[j]).take(MAX_CUPS).enumerate() {
            vt.cups[i] = TrueCup {
                x_px: c.x as f32,
                y_px: c.y as f32,
                margin_px: c.margin_px as f32,
                row: c.row.clamp(i16::MIN as i32, i16::MAX as i32) as i16,
                col: c.col.clamp(i16::MIN as i32, i16::MAX as i32) as i16,
            };
            if c.defect.is_some() {
                vt.defective |= 1 << i;
            }
            vt.count += 1;
        }
        Ok(Some(vt))
    }
}

impl std::fmt::Debug for SimSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SimSource")
            .field("cups", &self.scene.scene().substrate.cups.len())
            .field("angle_rad", &self.angle_rad)
            .field("truth_samples", &self.truth.newest().map(|t| t.seq))
            .finish()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shm_schema::StageTruth;

    fn source_at(pos: [f64; 2], vel: [f64; 2], angle: f64) -> SimSource {
        let mut s = SimSource::new(sim::vga_scene(3, 0.7), angle, 1);
        for k in 0..8u64 {
            let t = k as f64 * 250e-6;
            s.truth.push(StageTruth {
                t_ns: k * 250_000,
                pos_um: [pos[0] + vel[0] * t, pos[1] + vel[1] * t],
                vel_um_s: vel,
                ..Default::default()
            });
        }
        s
    }

    fn roi() -> Window {
        Window {
            mode: FrameMode::Roi,
            width: 132,
            height: 45,
            offset_x: 263,
            offset_y: 224,
        }
    }

    #[test]
    fn the_view_position_appears_at_the_sensor_centre() {
        // View on cup (10, 5)'s nominal centre: that cup sits at the sensor centre, i.e.
        // ROI pixel (66, 22).
        let mut s = source_at([5.0 * 264.0, 10.0 * 90.0], [0.0; 2], 0.0);
        let exp = Exposure {
            seq: 9,
            t_start_ns: 1_000_000,
            t_mid_ns: 1_100_000,
            t_end_ns: 1_200_000,
        };
        let mut px = vec![0u8; 132 * 45];
        let vt = s.capture(&roi(), &exp, &mut px).expect("frame").expect("truth");
        assert_eq!((vt.seq, vt.t_exposure_ns), (9, 1_100_000));
        let c = vt.cups()[0];
        assert_eq!((c.row, c.col), (10, 5));
        // Within the substrate's per-cup scatter (0.5 µm ≈ 0.1 px, 4σ).
        assert!((c.x_px - 66.0).abs() < 0.4 && (c.y_px - 22.0).abs() < 0.4, "{c:?}");
        assert!(vt.count >= 9);
        // Bright cups on the dark bank at the centre.
        assert!(px[22 * 132 + 66] > 150 && px[22 * 132 + 88] < 100);
    }

    #[test]
    fn on_a_rotated_substrate_the_stage_position_of_a_cup_is_its_rotated_position() {
        // Cup (10, 5) at the image centre: the stage at R(a)·(5·264, 10·90).
        let a = 0.8f64.to_radians();
        let s_cup = [5.0 * 264.0, 10.0 * 90.0];
        let p = [
            a.cos() * s_cup[0] - a.sin() * s_cup[1],
            a.sin() * s_cup[0] + a.cos() * s_cup[1],
        ];
        let mut s = source_at(p, [20_000.0, 0.0], a);
        let exp = Exposure {
            seq: 1,
            t_start_ns: 1_000_000,
            t_mid_ns: 1_100_000,
            t_end_ns: 1_200_000,
        };
        let v = s.view(&roi(), &exp).expect("view");
        // Moving along stage x moves the image along x only.
        assert!(
            v.motion_px[1].abs() < 1e-12 && v.motion_px[0] < 0.0,
            "{:?}",
            v.motion_px
        );
        // At mid-exposure (1.1 ms after the first truth at p) the stage has moved 22 µm.
        let mut px = vec![0u8; 132 * 45];
        let vt = s.capture(&roi(), &exp, &mut px).expect("frame").expect("truth");
        let c = vt.cups()[0];
        assert_eq!((c.row, c.col), (10, 5));
        assert!(
            (c.x_px - (66.0 - 22.0 / 6.0)).abs() < 0.4 && (c.y_px - 22.0).abs() < 0.4,
            "{c:?}"
        );
    }

    #[test]
    fn motion_over_the_exposure_is_the_stage_travel_in_image_pixels() {
        // 30 mm/s along x for 200 µs: 6 µm = 1 px; the image moves the other way.
        let s = source_at([1320.0, 900.0], [30_000.0, 0.0], 0.0);
        let exp = Exposure {
            seq: 1,
            t_start_ns: 1_000_000,
            t_mid_ns: 1_100_000,
            t_end_ns: 1_200_000,
        };
        let v = s.view(&roi(), &exp).expect("view");
        assert!(
            (v.motion_px[0] + 1.0).abs() < 1e-9 && v.motion_px[1].abs() < 1e-9,
            "{:?}",
            v.motion_px
        );
        assert!((v.centre_um[0] - (1320.0 + 30_000.0 * 1.1e-3)).abs() < 1e-6);
    }

    #[test]
    fn no_truth_no_frame() {
        let mut s = SimSource::new(sim::vga_scene(3, 0.7), 0.0, 1);
        let exp = Exposure {
            seq: 1,
            t_start_ns: 0,
            t_mid_ns: 1,
            t_end_ns: 2,
        };
        let mut px = vec![0u8; 132 * 45];
        assert_eq!(s.capture(&roi(), &exp, &mut px), Err(SourceError::NoTruth));
        assert!(matches!(
            s.capture(&roi(), &exp, &mut px[..10]),
            Err(SourceError::Buffer { .. })
        ));
    }
}
