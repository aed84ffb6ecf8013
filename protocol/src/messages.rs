//! Link messages: Hello, CloudFrame (whole, or as FrameChunks), SteerCommand,
//! FrameTiming, Telemetry, Ping/Pong.
//!
//! Times are microseconds on the sender's monotonic clock unless named
//! otherwise; the session's Ping/Pong exchange estimates the offset between
//! the two clocks. Velocities follow ROS `geometry_msgs/Twist`: linear m/s
//! along the rover's x (forward), angular rad/s about z (up, positive = left).

use serde::{Deserialize, Serialize};

use crate::camera::{Extrinsics, Intrinsics};

/// Version of the message set; a peer with another version is refused.
pub const PROTOCOL_VERSION: u16 = 4;

/// Identifies a depth/point codec on the wire and in recordings.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[repr(u8)]
pub enum CodecId {
    /// Raw little-endian u16 depth.
    Raw16 = 0,
    /// Lossless depth: predictor + entropy stage.
    DepthLossless = 1,
    /// Lossy depth with error bounded below the D435's own noise.
    DepthSensorPrecision = 2,
    /// Quantized points for unorganized clouds.
    QuantizedPoints = 3,
}

/// Why a rover id or server name is not in canonical form.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum NameError {
    #[error("must be 1..=63 characters")]
    Length,
    #[error("only lowercase letters, digits and '-' are allowed")]
    Characters,
    #[error("must not start or end with '-'")]
    Hyphen,
    #[error("must not be all digits")]
    AllDigits,
}

/// Checks a rover id or server name is one canonical DNS label: it goes into
/// a certificate's subjectAltName, and DNS matching ignores case and a
/// trailing dot, so only one spelling (lowercase, no dot) may exist — else
/// `ROVER-1`, `Rover-1` and `rover-1.` would be three more rovers on one certificate.
pub fn check_name(name: &str) -> Result<(), NameError> {
    if name.is_empty() || name.len() > 63 {
        return Err(NameError::Length);
    }
    if !name.bytes().all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == b'-') {
        return Err(NameError::Characters);
    }
    if name.starts_with('-') || name.ends_with('-') {
        return Err(NameError::Hyphen);
    }
    if name.bytes().all(|c| c.is_ascii_digit()) {
        return Err(NameError::AllDigits);
    }
    Ok(())
}

/// First message of a connection, rover → station.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Hello {
    pub protocol_version: u16,
    pub rover_id: String,
    pub camera_model: String,
    pub intrinsics: Intrinsics,
    pub extrinsics: Extrinsics,
    /// Metres per depth unit of the frames this rover sends.
    pub depth_unit_m: f32,
    /// Codecs the rover can send, preferred first.
    #[serde(deserialize_with = "crate::wire::short_seq")]
    pub codecs: Vec<CodecId>,
}

/// The station's answer to [`Hello`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum HelloReply {
    Accepted {
        protocol_version: u16,
        station_id: String,
        /// The codec the station wants frames in.
        codec: CodecId,
        /// Commands older than this (µs) are void; the rover's watchdog timeout.
        command_timeout_us: u64,
    },
    Rejected { reason: String },
}

/// One depth frame, rover → station.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CloudFrame {
    pub sequence: u64,
    /// Capture time on the rover clock (µs): what latency is measured from.
    pub capture_us: u64,
    /// The source's own time of the capture (µs): the camera's frame clock,
    /// the simulator's time, a recording's original time. Motion (obstacle
    /// tracking) is measured on it, so a lock-step simulation or a replay
    /// gives the same velocities however fast the host runs.
    pub source_us: u64,
    /// Time the rover handed the frame to the link (µs, rover clock).
    pub sent_us: u64,
    pub codec: CodecId,
    /// Image size of the encoded depth (after any decimation on the rover).
    pub width: u32,
    pub height: u32,
    /// Intrinsics for this frame (decimation changes them).
    pub intrinsics: Intrinsics,
    /// The rover's odometry pose at capture, if it has odometry.
    pub odometry: Option<Pose2D>,
    // serde_bytes: the same bytes on the wire as a plain Vec<u8>, copied in one go.
    #[serde(with = "serde_bytes")]
    pub payload: Vec<u8>,
}

/// A planar pose in the rover's odometry frame (x forward at start, y left).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct Pose2D {
    pub x_m: f32,
    pub y_m: f32,
    /// Heading, rad, positive counter-clockwise.
    pub yaw_rad: f32,
}

impl Pose2D {
    /// The body frame at this pose as a transform, its sine and cosine worked
    /// out once: for moving many points between the frames.
    pub fn frame(&self) -> BodyFrame {
        let (sin, cos) = self.yaw_rad.sin_cos();
        BodyFrame { origin: [self.x_m, self.y_m], sin, cos }
    }

    /// A point of the odometry frame in the body frame at this pose (x forward, y left).
    pub fn to_body(&self, p: [f32; 2]) -> [f32; 2] {
        self.frame().to_body(p)
    }

    /// A vector of the odometry frame (a velocity) in the body frame's axes.
    pub fn rotate_to_body(&self, v: [f32; 2]) -> [f32; 2] {
        self.frame().rotate_to_body(v)
    }

    /// A point of the body frame at this pose in the odometry frame.
    pub fn to_odom(&self, p: [f32; 2]) -> [f32; 2] {
        self.frame().to_odom(p)
    }
}

/// The rigid transform between the odometry frame and the body frame at one
/// pose ([`Pose2D::frame`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BodyFrame {
    origin: [f32; 2],
    sin: f32,
    cos: f32,
}

impl BodyFrame {
    /// A point of the odometry frame in the body frame.
    pub fn to_body(&self, p: [f32; 2]) -> [f32; 2] {
        self.rotate_to_body([p[0] - self.origin[0], p[1] - self.origin[1]])
    }

    /// A vector of the odometry frame in the body frame's axes.
    pub fn rotate_to_body(&self, v: [f32; 2]) -> [f32; 2] {
        let (s, c) = (self.sin, self.cos);
        [c * v[0] + s * v[1], -s * v[0] + c * v[1]]
    }

    /// A point of the body frame in the odometry frame.
    pub fn to_odom(&self, p: [f32; 2]) -> [f32; 2] {
        // Summed left to right from the origin, as the planner and tracker
        // always did: their closed-loop runs stay bit for bit what they were.
        let (s, c) = (self.sin, self.cos);
        [self.origin[0] + c * p[0] - s * p[1], self.origin[1] + s * p[0] + c * p[1]]
    }

    /// A vector of the body frame in the odometry frame's axes.
    pub fn rotate_to_odom(&self, v: [f32; 2]) -> [f32; 2] {
        let (s, c) = (self.sin, self.cos);
        [c * v[0] - s * v[1], s * v[0] + c * v[1]]
    }
}

/// Why the station issued a command; shown to the operator and logged.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum SteerReason {
    /// Path ahead is clear.
    Clear,
    /// Steering around an obstacle.
    Obstacle,
    /// Boxed in: stop and turn in place.
    Blocked,
    /// No ground seen ahead (drop-off or blind camera): stop.
    NoGround,
    /// Goal reached.
    GoalReached,
    /// The operator asked for a stop.
    OperatorStop,
    /// The station has no recent frame to base a command on.
    StaleFrame,
    /// Giving way to a moving obstacle: waiting for it to pass, or backing off
    /// from one coming at the rover.
    Yield,
}

/// Velocity command in ROS Twist units.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct Twist {
    /// Forward speed, m/s.
    pub linear_mps: f32,
    /// Turn rate about up, rad/s (positive turns left).
    pub angular_radps: f32,
}

impl Twist {
    pub const STOP: Twist = Twist { linear_mps: 0.0, angular_radps: 0.0 };
}

/// A steering command, station → rover.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SteerCommand {
    /// Strictly increasing per connection; the rover drops anything not newer.
    pub sequence: u64,
    /// The frame whose obstacles this command answers.
    pub frame_sequence: u64,
    /// Issue time on the station clock (µs).
    pub issued_us: u64,
    /// Expiry on the rover clock (µs): the station converts with its offset estimate.
    pub expires_rover_us: u64,
    pub twist: Twist,
    pub reason: SteerReason,
}

/// The rover's drive state, as reported in telemetry.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum DriveState {
    /// Applying a fresh command.
    Driving,
    /// Stopped by the watchdog: no valid command within the timeout.
    WatchdogStop,
    /// Stopped because the camera stalled.
    CameraStall,
    /// Stopped on a command (reason != Clear/Obstacle).
    CommandedStop,
}

/// Link statistics the rover reports.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct LinkStats {
    pub frames_sent: u64,
    pub frames_dropped: u64,
    pub frames_reset: u64,
    pub commands_applied: u64,
    pub commands_rejected: u64,
    pub rtt_us: u64,
}

/// Latency of one frame through the loop, on the rover clock (µs).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct FrameLatency {
    pub frame_sequence: u64,
    pub capture_us: u64,
    /// When the station received it, converted to the rover clock.
    pub received_us: u64,
    pub processed_us: u64,
    pub command_issued_us: u64,
    pub command_applied_us: u64,
}

/// Rover → station status report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Telemetry {
    /// Rover clock (µs).
    pub time_us: u64,
    pub drive_state: DriveState,
    /// What the motors are doing now.
    pub applied: Twist,
    pub battery_v: Option<f32>,
    pub link: LinkStats,
    /// Latency of the last frame whose command was applied.
    pub last_latency: Option<FrameLatency>,
    /// The rover's degradation level now (0 = best; `session.degrade.levels`).
    pub degradation_level: u8,
}

/// Clock-offset probe; either side may send it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Ping {
    pub nonce: u64,
    /// Sender's clock at send (µs).
    pub sent_us: u64,
}

/// Answer to a [`Ping`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Pong {
    pub nonce: u64,
    /// The ping's `sent_us`, echoed.
    pub ping_sent_us: u64,
    /// Responder's clock when it answered (µs).
    pub reply_us: u64,
}

/// Everything the rover sends.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum RoverMessage {
    Hello(Hello),
    Frame(CloudFrame),
    Telemetry(Telemetry),
    Ping(Ping),
    Pong(Pong),
    /// One shard of a frame sent as datagrams ([`crate::frame_fec`]).
    FrameChunk(FrameChunk),
}

impl RoverMessage {
    /// Whether it should travel as a datagram when the path takes one (else on
    /// the control stream): time-critical and superseded soon (ping, pong,
    /// frame shards) rather than a record that must arrive (hello, telemetry).
    pub fn prefers_datagram(&self) -> bool {
        matches!(self, RoverMessage::Ping(_) | RoverMessage::Pong(_) | RoverMessage::FrameChunk(_))
    }
}

/// One Reed–Solomon shard of a frame sent as QUIC datagrams, rover → station.
///
/// The frame's bytes (a whole [`crate::wire::encode_frame_stream`] message)
/// are cut into `originals` shards of equal size (the last zero-padded);
/// `recoveries` more shards are computed from them. Any `originals` of the
/// `originals + recoveries` rebuild the frame ([`crate::frame_fec`]).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct FrameChunk {
    pub frame_sequence: u64,
    /// Length of the frame's bytes before padding.
    pub frame_bytes: u32,
    pub originals: u16,
    pub recoveries: u16,
    /// `0..originals` are original shards, `originals..originals + recoveries` recovery shards.
    pub index: u16,
    #[serde(with = "serde_bytes")]
    pub shard: Vec<u8>,
}

/// When the station received and finished processing a frame, converted to
/// the rover clock (µs), so the rover can account latency per frame on one clock.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
pub struct FrameTiming {
    pub frame_sequence: u64,
    pub received_us: u64,
    pub processed_us: u64,
    /// Obstacles the station found in the frame.
    pub obstacles: u32,
}

/// Everything the station sends.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum StationMessage {
    HelloReply(HelloReply),
    Steer(SteerCommand),
    Ping(Ping),
    Pong(Pong),
    /// Sent once per processed frame, before the first command answering it.
    FrameTiming(FrameTiming),
}

impl StationMessage {
    /// Whether it should travel as a datagram when the path takes one: all
    /// but the handshake reply, since commands are repeated and a late one is
    /// worse than a lost one.
    pub fn prefers_datagram(&self) -> bool {
        !matches!(self, StationMessage::HelloReply(_))
    }
}

#[cfg(test)]
mod pose_tests {
    use super::*;

    #[test]
    fn body_and_odometry_frames_are_inverse_and_match_the_heading() {
        let pose = Pose2D { x_m: 2.0, y_m: -1.0, yaw_rad: std::f32::consts::FRAC_PI_2 };
        // Facing +y: 1 m ahead of the rover is (2, 0) in odometry; 1 m to its left is (1, -1).
        let near = |a: [f32; 2], b: [f32; 2]| (a[0] - b[0]).abs() < 1e-5 && (a[1] - b[1]).abs() < 1e-5;
        assert!(near(pose.to_odom([1.0, 0.0]), [2.0, 0.0]), "{:?}", pose.to_odom([1.0, 0.0]));
        assert!(near(pose.to_odom([0.0, 1.0]), [1.0, -1.0]));
        assert!(near(pose.to_body([2.0, 0.0]), [1.0, 0.0]));
        // A velocity only turns.
        assert!(near(pose.rotate_to_body([0.0, 3.0]), [3.0, 0.0]));
        assert!(near(pose.frame().rotate_to_odom([3.0, 0.0]), [0.0, 3.0]));
        let f = Pose2D { x_m: -0.3, y_m: 4.2, yaw_rad: 2.5 }.frame();
        for p in [[0.0, 0.0], [1.5, -2.0], [-7.0, 0.25]] {
            assert!(near(f.to_body(f.to_odom(p)), p) && near(f.to_odom(f.to_body(p)), p), "{p:?}");
        }
    }
}
