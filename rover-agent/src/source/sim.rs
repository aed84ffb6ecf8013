//! The simulator's virtual D435 as a [`FrameSource`]: each frame steps the
//! shared [`Sim`](rover_sim::Sim) (see `rover_sim` for lock-step timing)
//! and renders the camera from the rover's new pose, with odometry.

use std::time::{Duration, Instant};

use protocol::camera::DepthImage;

use super::{Frame, FrameSource, SourceError, SourceInfo};
use rover_sim::SimHandle;

/// Virtual camera over a shared simulation.
pub struct SimCamera {
    sim: SimHandle,
    sequence: u64,
    /// Sequence of the first frame rendered at the current sim instant.
    instant_first: Option<u64>,
    started: Instant,
    labels: Vec<u16>,
}

impl SimCamera {
    pub fn new(sim: SimHandle) -> Self {
        SimCamera { sim, sequence: 0, instant_first: None, started: Instant::now(), labels: Vec::new() }
    }

    /// Ground-truth labels of the last frame (see `sim::render::LABEL_*`).
    pub fn labels(&self) -> &[u16] {
        &self.labels
    }
}

impl FrameSource for SimCamera {
    fn info(&self) -> SourceInfo {
        let sim = self.sim.lock();
        let cam = sim.config().camera;
        SourceInfo {
            camera_model: "Simulated Intel RealSense D435".into(),
            intrinsics: sim.intrinsics(),
            extrinsics: cam.extrinsics,
            depth_unit_m: 0.001,
            fps: Some(cam.fps),
        }
    }

    fn next_frame(&mut self) -> Result<Option<Frame>, SourceError> {
        if self.sim.lock().is_finished() {
            return Ok(None);
        }
        let advanced = self.sim.step_after_frame(self.instant_first);
        let (timing, fps) = {
            let s = self.sim.lock();
            (s.config().timing, s.config().camera.fps)
        };
        if timing.realtime {
            // Pace to the wall clock: frame n is due n/fps after the first.
            let due = self.started + Duration::from_secs_f64(self.sequence as f64 / fps as f64);
            let now = Instant::now();
            if due > now {
                std::thread::sleep(due - now);
            }
        }
        let mut sim = self.sim.lock();
        if sim.is_finished() {
            return Ok(None);
        }
        let intr = sim.intrinsics();
        let mut data = Vec::with_capacity(intr.pixels());
        sim.render(&mut data, &mut self.labels);
        let frame = Frame {
            sequence: self.sequence,
            capture_us: (sim.stats().sim_time_s * 1e6) as u64,
            intrinsics: intr,
            extrinsics: sim.config().camera.extrinsics,
            depth: DepthImage { width: intr.width, height: intr.height, depth_unit_m: 0.001, data },
            odometry: Some(sim.odometry()),
        };
        if advanced || self.instant_first.is_none() {
            self.instant_first = Some(self.sequence);
        }
        self.sequence += 1;
        Ok(Some(frame))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rover_sim::{SharedSim, Sim, SimCameraConfig, SimConfig, SimTiming};
    use rover_sim::world::World;
    use protocol::messages::Twist;

    #[test]
    fn frames_carry_odometry_and_follow_the_drive() {
        let cfg = SimConfig {
            camera: SimCameraConfig { width: 212, height: 120, ..Default::default() },
            timing: SimTiming { lockstep: true, realtime: false, lockstep_wait_ms: 10 },
            ..Default::default()
        };
        let h = SharedSim::new(Sim::new(World::bundled("indoor_three").unwrap(), cfg).unwrap());
        let mut cam = SimCamera::new(h.clone());
        let info = cam.info();
        assert_eq!((info.intrinsics.width, info.intrinsics.height), (212, 120));
        let f0 = cam.next_frame().unwrap().unwrap();
        assert_eq!(f0.sequence, 0);
        assert_eq!(f0.depth.data.len(), 212 * 120);
        assert!(f0.depth.data.iter().any(|&d| d > 0));
        assert_eq!(f0.odometry.unwrap().x_m, 0.0);
        // No command for frame 0: the sim holds, and the held frame is identical.
        let f1 = cam.next_frame().unwrap().unwrap();
        assert_eq!((f1.sequence, f1.capture_us), (1, 0));
        assert_eq!(f1.depth, f0.depth);
        // A command answering frame 1 (a re-render of frame 0's instant) moves the rover before frame 2.
        h.apply(Twist { linear_mps: 0.5, angular_radps: 0.0 }, Some(1));
        let f2 = cam.next_frame().unwrap().unwrap();
        assert!(f2.capture_us > 0 && f2.odometry.unwrap().x_m > 0.0, "{:?}", f2.odometry);
        h.finish();
        assert!(cam.next_frame().unwrap().is_none(), "finished sim ends the stream");
    }
}
