//! Fixtures shared by the session tests, and the tests spanning both ends' configs.

use super::*;
use crate::camera::{Extrinsics, Intrinsics};
use crate::messages::{CodecId, Hello};

pub(super) const MS: u64 = 1000;

pub(super) fn hello() -> Hello {
    Hello {
        protocol_version: PROTOCOL_VERSION,
        rover_id: "r1".into(),
        camera_model: "sim".into(),
        intrinsics: Intrinsics::from_fov(424, 240, 1.5, 1.0),
        extrinsics: Extrinsics::default(),
        depth_unit_m: 0.001,
        codecs: vec![CodecId::Raw16],
    }
}

#[test]
fn configs_validate() {
    RoverSessionConfig::default().validate().unwrap();
    StationSessionConfig::default().validate().unwrap();
    let mut c = RoverSessionConfig::default();
    c.command_timeout_ms = 0;
    assert_eq!(c.validate().unwrap_err().key, "command_timeout_ms");
    let mut c = RoverSessionConfig::default();
    c.degrade.levels.clear();
    assert!(c.validate().is_err());
    let mut s = StationSessionConfig::default();
    s.command_interval_ms = 100; // below 20 Hz
    assert!(s.validate().is_err());
}
