//! The simulator's drive: applies twists to the shared simulated rover.

use protocol::messages::Twist;

use super::{ApplyInfo, DriveBackend, DriveError};
use rover_sim::SimHandle;

/// Drive backend over a shared simulation (pair it with `source::sim::SimCamera`).
pub struct SimDrive {
    sim: SimHandle,
}

impl SimDrive {
    pub fn new(sim: SimHandle) -> Self {
        SimDrive { sim }
    }
}

impl DriveBackend for SimDrive {
    fn name(&self) -> &'static str {
        "sim"
    }

    fn apply(&mut self, twist: Twist, _now_us: u64) -> Result<(), DriveError> {
        self.sim.apply(twist, None);
        Ok(())
    }

    fn apply_with(&mut self, twist: Twist, _now_us: u64, info: &ApplyInfo) -> Result<(), DriveError> {
        if !(twist.linear_mps.is_finite() && twist.angular_radps.is_finite()) {
            return Err(DriveError::Io { backend: "sim", detail: format!("non-finite twist {twist:?}") });
        }
        self.sim.apply(twist, info.frame_sequence);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rover_sim::world::World;
    use rover_sim::{SharedSim, Sim, SimConfig};

    #[test]
    fn applies_reach_the_sim_and_bad_twists_are_refused() {
        let h = SharedSim::new(Sim::new(World::bundled("clutter").unwrap(), SimConfig::default()).unwrap());
        let mut d = SimDrive::new(h.clone());
        let tw = Twist { linear_mps: 0.3, angular_radps: 0.1 };
        d.apply_with(tw, 0, &ApplyInfo { frame_sequence: Some(3), ..Default::default() }).unwrap();
        assert_eq!(h.lock().applied(), tw);
        d.apply(Twist::STOP, 0).unwrap();
        assert_eq!(h.lock().applied(), Twist::STOP);
        let bad = Twist { linear_mps: f32::NAN, angular_radps: 0.0 };
        assert!(d.apply_with(bad, 0, &ApplyInfo::default()).is_err());
    }
}
