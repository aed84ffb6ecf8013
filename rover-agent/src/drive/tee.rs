//! Two drives fed the same commands: motors (or the simulator) plus the log
//! drive, so a run can be both driven and recorded line by line.

use protocol::messages::Twist;

use super::{ApplyInfo, DriveBackend, DriveError};

/// Applies every twist to `first`, then to `second`. An error in either is
/// returned (the first one's first): a recording that stops working must be
/// as loud as a motor that does.
pub struct Tee<A, B> {
    pub first: A,
    pub second: B,
}

impl<A: DriveBackend, B: DriveBackend> DriveBackend for Tee<A, B> {
    fn name(&self) -> &'static str {
        self.first.name()
    }

    fn apply(&mut self, twist: Twist, now_us: u64) -> Result<(), DriveError> {
        self.apply_with(twist, now_us, &ApplyInfo::default())
    }

    fn apply_with(&mut self, twist: Twist, now_us: u64, info: &ApplyInfo) -> Result<(), DriveError> {
        let a = self.first.apply_with(twist, now_us, info);
        let b = self.second.apply_with(twist, now_us, info);
        a.and(b)
    }

    fn odometry_feed(&self) -> Option<super::OdometryFeed> {
        self.first.odometry_feed().or_else(|| self.second.odometry_feed())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::drive::log::{LogDrive, LogLine};

    struct Failing;
    impl DriveBackend for Failing {
        fn name(&self) -> &'static str {
            "failing"
        }
        fn apply(&mut self, _: Twist, _: u64) -> Result<(), DriveError> {
            Err(DriveError::Io { backend: "failing", detail: "unplugged".into() })
        }
    }

    #[test]
    fn both_sides_get_every_command_and_a_failure_is_returned() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("drive.jsonl");
        let mut t = Tee { first: Failing, second: LogDrive::open(&path).unwrap() };
        let info = ApplyInfo { reason: Some(protocol::messages::SteerReason::OperatorStop), ..Default::default() };
        let e = t.apply_with(Twist::STOP, 5, &info).unwrap_err();
        assert!(e.to_string().contains("unplugged"), "{e}");
        drop(t);
        let text = std::fs::read_to_string(&path).unwrap();
        let line: LogLine = serde_json::from_str(text.lines().next().unwrap()).unwrap();
        assert_eq!((line.t_us, line.reason), (5, Some(protocol::messages::SteerReason::OperatorStop)), "the log still got it");
    }
}
