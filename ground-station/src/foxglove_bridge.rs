//! The station's view in Foxglove's schemas, live (a Foxglove WebSocket
//! server: Foxglove and ROS tooling connect without a bridge) and recorded
//! (MCAP, the format rosbag2 writes by default). Both are sinks of one
//! `foxglove::Context`, fed every processed [`FrameView`].
//!
//! Per rover `R` (frames: `odom`, `R/base_link` x forward / y left / z up):
//! - `/R/cloud` `foxglove.PointCloud`: the voxels (x, y, z, class: 0 ground,
//!   1 obstacle, 2 hazard) in `R/base_link`;
//! - `/R/scene` `foxglove.SceneUpdate`: obstacle boxes (moving ones with a
//!   1 s velocity arrow), tracked movers, the planned heading and the goal;
//! - `/R/depth` `foxglove.RawImage`: the depth thumbnail, `16UC1` in mm;
//! - `/tf` `foxglove.FrameTransform`: `odom` → `R/base_link` from odometry,
//!   and `R/base_link` → `R/camera` (the optical frame) from the mount.
//!
//! Encoding happens only while a sink listens (a connected client or an
//! open MCAP file). The MCAP file is flushed at least every second, so a
//! crashed station loses at most the last second.

use std::collections::HashMap;
use std::fs::File;
use std::io::BufWriter;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime};

use ::foxglove::messages::{
    packed_element_field::NumericType, ArrowPrimitive, Color, CubePrimitive, CylinderPrimitive, FrameTransform, PackedElementField, PointCloud, Pose,
    Quaternion, RawImage, SceneEntity, SceneUpdate, SpherePrimitive, TextPrimitive, Timestamp, Vector3,
};
use ::foxglove::{Channel, Context, McapWriterHandle, WebSocketServer, WebSocketServerHandle};

use crate::live::ViewSink;
use crate::view::FrameView;

/// The `[foxglove]` table of `station.toml`: the live server.
#[derive(Debug, Clone, PartialEq, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FoxgloveConfig {
    /// Run the Foxglove WebSocket server.
    pub enabled: bool,
    /// Loopback only: the protocol has no authentication (tunnel it over ssh
    /// to look from another machine).
    pub listen: SocketAddr,
}

impl Default for FoxgloveConfig {
    fn default() -> Self {
        FoxgloveConfig { enabled: true, listen: SocketAddr::from(([127, 0, 0, 1], 8765)) }
    }
}

impl FoxgloveConfig {
    /// Checks every value; keys are relative to the `foxglove` table.
    pub fn validate(&self) -> Result<(), protocol::config::ConfigError> {
        if self.enabled && !self.listen.ip().is_loopback() {
            return Err(protocol::config::ConfigError::new(
                "listen",
                format!("{} is not loopback: the Foxglove protocol has no authentication (use 127.0.0.1 and an ssh tunnel)", self.listen),
            ));
        }
        Ok(())
    }
}

/// Errors starting the Foxglove outputs.
#[derive(Debug, thiserror::Error)]
pub enum FoxgloveError {
    #[error("foxglove server on {addr}: {detail}")]
    Server { addr: SocketAddr, detail: String },
    #[error("foxglove server on {0}: not loopback (the Foxglove protocol has no authentication); listen on 127.0.0.1")]
    NotLoopback(SocketAddr),
    #[error("MCAP recording {path}: {detail}")]
    Mcap { path: PathBuf, detail: String },
}

struct RoverChannels {
    cloud: Channel<PointCloud>,
    scene: Channel<SceneUpdate>,
    depth: Channel<RawImage>,
}

struct Recording {
    handle: McapWriterHandle<BufWriter<File>>,
    path: PathBuf,
    last_flush: Instant,
}

/// The Foxglove server and/or MCAP recording of the station's views.
pub struct FoxgloveBridge {
    ctx: Arc<Context>,
    tf: Channel<FrameTransform>,
    rovers: Mutex<HashMap<String, Arc<RoverChannels>>>,
    server: Mutex<Option<WebSocketServerHandle>>,
    recording: Mutex<Option<Recording>>,
}

const MCAP_FLUSH_EVERY: Duration = Duration::from_secs(1);

impl FoxgloveBridge {
    /// Starts the live server on `listen` (loopback only) and/or records to a
    /// new MCAP file in `record_dir` (inside a tokio runtime).
    pub async fn start(listen: Option<SocketAddr>, record_dir: Option<&Path>) -> Result<Arc<FoxgloveBridge>, FoxgloveError> {
        let ctx = Context::new();
        let server = match listen {
            Some(addr) if !addr.ip().is_loopback() => return Err(FoxgloveError::NotLoopback(addr)),
            Some(addr) => Some(
                WebSocketServer::new()
                    .name("ground-station")
                    .bind(addr.ip().to_string(), addr.port())
                    .context(&ctx)
                    .start()
                    .await
                    .map_err(|e| FoxgloveError::Server { addr, detail: e.to_string() })?,
            ),
            None => None,
        };
        let recording = match record_dir {
            Some(dir) => Some(open_recording(&ctx, dir)?),
            None => None,
        };
        if let Some(s) = &server {
            tracing::info!(port = s.port(), "foxglove server");
        }
        if let Some(r) = &recording {
            tracing::info!(path = %r.path.display(), "recording MCAP");
        }
        let tf = ctx.channel_builder("/tf").build();
        Ok(Arc::new(FoxgloveBridge { ctx, tf, rovers: Mutex::new(HashMap::new()), server: Mutex::new(server), recording: Mutex::new(recording) }))
    }

    /// The live server's address, if one runs.
    pub fn server_port(&self) -> Option<u16> {
        self.server.lock().unwrap_or_else(|e| e.into_inner()).as_ref().map(|s| s.port())
    }

    /// The MCAP file being written, if any.
    pub fn recording_path(&self) -> Option<PathBuf> {
        self.recording.lock().unwrap_or_else(|e| e.into_inner()).as_ref().map(|r| r.path.clone())
    }

    /// Stops the server and closes the MCAP file (its summary written).
    pub async fn shutdown(&self) -> Result<(), FoxgloveError> {
        let server = self.server.lock().unwrap_or_else(|e| e.into_inner()).take();
        if let Some(s) = server {
            s.stop().wait().await;
        }
        self.close_recording()
    }

    /// Closes the MCAP file (also done by [`shutdown`](Self::shutdown)).
    pub fn close_recording(&self) -> Result<(), FoxgloveError> {
        let rec = self.recording.lock().unwrap_or_else(|e| e.into_inner()).take();
        if let Some(r) = rec {
            r.handle.close().map_err(|e| FoxgloveError::Mcap { path: r.path.clone(), detail: e.to_string() })?;
            tracing::info!(path = %r.path.display(), "MCAP closed");
        }
        Ok(())
    }

    fn channels(&self, rover: &str) -> Arc<RoverChannels> {
        let mut g = self.rovers.lock().unwrap_or_else(|e| e.into_inner());
        g.entry(rover.to_string())
            .or_insert_with(|| {
                Arc::new(RoverChannels {
                    cloud: self.ctx.channel_builder(format!("/{rover}/cloud")).build(),
                    scene: self.ctx.channel_builder(format!("/{rover}/scene")).build(),
                    depth: self.ctx.channel_builder(format!("/{rover}/depth")).build(),
                })
            })
            .clone()
    }

    /// Publishes one frame, stamped `time` (the wall clock live, the
    /// recording's clock on replay).
    pub fn publish(&self, rover: &str, view: &FrameView, time: SystemTime) {
        let ch = self.channels(rover);
        let ns = time.duration_since(SystemTime::UNIX_EPOCH).map(|d| d.as_nanos() as u64).unwrap_or(0);
        let stamp = Some(Timestamp::new((ns / 1_000_000_000) as u32, (ns % 1_000_000_000) as u32));
        let base = format!("{rover}/base_link");
        if let Some(p) = view.pose {
            self.tf.log_with_time(
                &FrameTransform {
                    timestamp: stamp,
                    parent_frame_id: "odom".into(),
                    child_frame_id: base.clone(),
                    translation: Some(Vector3 { x: p.x as f64, y: p.y as f64, z: 0.0 }),
                    rotation: Some(yaw_quaternion(p.yaw)),
                },
                ns,
            );
        }
        if let Some(c) = view.camera {
            let [x, y, z, w] = c.rotation_xyzw.map(|v| v as f64);
            let [tx, ty, tz] = c.translation.map(|v| v as f64);
            self.tf.log_with_time(
                &FrameTransform {
                    timestamp: stamp,
                    parent_frame_id: base.clone(),
                    child_frame_id: format!("{rover}/camera"),
                    translation: Some(Vector3 { x: tx, y: ty, z: tz }),
                    rotation: Some(Quaternion { x, y, z, w }),
                },
                ns,
            );
        }
        ch.cloud.log_with_time(&cloud(view, &base, stamp), ns);
        ch.scene.log_with_time(&scene(view, &base, stamp), ns);
        if let Some(d) = &view.depth {
            if d.width > 0 {
                let data: Vec<u8> = d.mm.iter().flat_map(|v| v.to_le_bytes()).collect();
                ch.depth.log_with_time(
                    &RawImage { timestamp: stamp, frame_id: format!("{rover}/camera"), width: d.width, height: d.height, encoding: "16UC1".into(), step: d.width * 2, data: data.into() },
                    ns,
                );
            }
        }
        let mut rec = self.recording.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(r) = rec.as_mut() {
            if r.last_flush.elapsed() >= MCAP_FLUSH_EVERY {
                r.last_flush = Instant::now();
                if let Err(e) = r.handle.flush() {
                    tracing::warn!(path = %r.path.display(), error = %e, "MCAP flush failed");
                }
            }
        }
    }
}

impl ViewSink for FoxgloveBridge {
    fn frame(&self, rover_id: &str, view: &FrameView) {
        self.publish(rover_id, view, SystemTime::now());
    }
}

fn open_recording(ctx: &Arc<Context>, dir: &Path) -> Result<Recording, FoxgloveError> {
    let err = |path: &Path, e: &dyn std::fmt::Display| FoxgloveError::Mcap { path: path.to_path_buf(), detail: e.to_string() };
    std::fs::create_dir_all(dir).map_err(|e| err(dir, &e))?;
    let secs = SystemTime::now().duration_since(SystemTime::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
    // A new name every time: an existing recording is never overwritten.
    let mut n = 0;
    let path = loop {
        let p = dir.join(if n == 0 { format!("station-{secs}.mcap") } else { format!("station-{secs}-{n}.mcap") });
        if !p.exists() {
            break p;
        }
        n += 1;
    };
    let handle = ctx.mcap_writer().create_new_buffered_file(&path).map_err(|e| err(&path, &e))?;
    Ok(Recording { handle, path, last_flush: Instant::now() })
}

fn yaw_quaternion(yaw: f32) -> Quaternion {
    let h = yaw as f64 / 2.0;
    Quaternion { x: 0.0, y: 0.0, z: h.sin(), w: h.cos() }
}

fn pose(x: f32, y: f32, z: f32, yaw: f32) -> Option<Pose> {
    Some(Pose { position: Some(Vector3 { x: x as f64, y: y as f64, z: z as f64 }), orientation: Some(yaw_quaternion(yaw)) })
}

fn cloud(view: &FrameView, frame_id: &str, timestamp: Option<Timestamp>) -> PointCloud {
    let p = &view.points;
    let mut data = Vec::with_capacity(p.len() * 13);
    for i in 0..p.len() {
        for v in [p.x[i], p.y[i], p.z[i]] {
            data.extend_from_slice(&v.to_le_bytes());
        }
        data.push(p.class[i]);
    }
    let field = |name: &str, offset: u32, t: NumericType| PackedElementField { name: name.into(), offset, r#type: t as i32 };
    PointCloud {
        timestamp,
        frame_id: frame_id.into(),
        pose: pose(0.0, 0.0, 0.0, 0.0),
        point_stride: 13,
        fields: vec![field("x", 0, NumericType::Float32), field("y", 4, NumericType::Float32), field("z", 8, NumericType::Float32), field("class", 12, NumericType::Uint8)],
        data: data.into(),
    }
}

fn colour(r: f64, g: f64, b: f64, a: f64) -> Option<Color> {
    Some(Color { r, g, b, a })
}

fn scene(view: &FrameView, frame_id: &str, timestamp: Option<Timestamp>) -> SceneUpdate {
    // Each frame replaces the last: entities live a little longer than a frame interval.
    let lifetime = Some(::foxglove::messages::Duration::new(0, 300_000_000));
    let entity = |id: String| SceneEntity { timestamp, frame_id: frame_id.into(), id, lifetime, frame_locked: false, ..Default::default() };
    let mut entities = Vec::new();
    for (i, o) in view.obstacles.iter().enumerate() {
        let mut e = entity(format!("obstacle-{i}"));
        let c = if o.moving { colour(0.2, 0.8, 1.0, 0.6) } else { colour(1.0, 0.5, 0.1, 0.6) };
        e.cubes.push(CubePrimitive {
            pose: pose(o.center[0], o.center[1], (o.z[0] + o.z[1]) / 2.0, 0.0),
            size: Some(Vector3 { x: 2.0 * o.half[0] as f64, y: 2.0 * o.half[1] as f64, z: (o.z[1] - o.z[0]).max(0.01) as f64 }),
            color: c,
        });
        let speed = o.velocity[0].hypot(o.velocity[1]);
        if o.moving && speed > 0.0 {
            e.arrows.push(ArrowPrimitive {
                pose: pose(o.center[0], o.center[1], o.z[1], o.velocity[1].atan2(o.velocity[0])),
                shaft_length: speed as f64,
                shaft_diameter: 0.03,
                head_length: 0.1,
                head_diameter: 0.08,
                color: c,
            });
        }
        entities.push(e);
    }
    for m in &view.moving {
        let mut e = entity(format!("track-{}", m.track_id));
        e.cylinders.push(CylinderPrimitive {
            pose: pose(m.position[0], m.position[1], 0.01, 0.0),
            size: Some(Vector3 { x: 2.0 * m.radius_m as f64, y: 2.0 * m.radius_m as f64, z: 0.02 }),
            bottom_scale: 1.0,
            top_scale: 1.0,
            color: colour(0.2, 0.8, 1.0, 0.3),
        });
        entities.push(e);
    }
    if let Some(p) = &view.plan {
        let mut e = entity("plan".into());
        let heading = p.heading_rad.unwrap_or(0.0);
        e.arrows.push(ArrowPrimitive {
            pose: pose(0.0, 0.0, 0.05, heading),
            shaft_length: (p.linear_mps.abs() * 2.0).max(0.1) as f64,
            shaft_diameter: 0.04,
            head_length: 0.15,
            head_diameter: 0.1,
            color: if p.linear_mps == 0.0 && p.angular_radps == 0.0 { colour(1.0, 0.2, 0.2, 0.9) } else { colour(0.3, 1.0, 0.3, 0.9) },
        });
        // What was decided, in words, above the rover.
        e.texts.push(TextPrimitive {
            pose: pose(0.0, 0.0, 0.8, 0.0),
            billboard: true,
            font_size: 14.0,
            scale_invariant: true,
            color: colour(1.0, 1.0, 1.0, 1.0),
            text: format!("{:?} v {:+.2} m/s w {:+.2} rad/s clear {:.2} m", p.reason, p.linear_mps, p.angular_radps, p.clearance_m),
        });
        entities.push(e);
    }
    if let (Some(g), Some(pose_odom)) = (view.goal, view.pose) {
        // The goal is in odometry: put it in the rover's frame like everything else.
        let [gx, gy] = protocol::messages::Pose2D { x_m: pose_odom.x, y_m: pose_odom.y, yaw_rad: pose_odom.yaw }.to_body(g);
        let mut e = entity("goal".into());
        e.spheres.push(SpherePrimitive { pose: pose(gx, gy, 0.1, 0.0), size: Some(Vector3 { x: 0.2, y: 0.2, z: 0.2 }), color: colour(1.0, 0.3, 0.9, 0.9) });
        entities.push(e);
    }
    SceneUpdate { deletions: vec![], entities }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::view::{DepthThumb, ViewObstacle, ViewPlan, ViewPoints, ViewPose};
    use protocol::messages::SteerReason;

    fn view() -> FrameView {
        FrameView {
            sequence: 3,
            pose: Some(ViewPose { x: 1.0, y: 2.0, yaw: 0.5 }),
            goal: Some([4.0, 2.0]),
            camera: Some(crate::view::ViewCamera::from(&protocol::camera::Extrinsics::default())),
            points: ViewPoints { x: vec![1.0, 2.0], y: vec![0.0, 0.5], z: vec![0.0, 0.3], class: vec![0, 1] },
            obstacles: vec![ViewObstacle { track_id: 2, center: [2.0, 0.5], half: [0.2, 0.2], z: [0.0, 0.5], distance_m: 1.8, velocity: [0.5, 0.0], moving: true, confirmed: true }],
            plan: Some(ViewPlan { reason: SteerReason::Obstacle, linear_mps: 0.3, angular_radps: 0.1, heading_rad: Some(0.2), aim_rad: 0.1, clearance_m: 1.0, goal_bearing_rad: 0.0, goal_distance_m: Some(3.0) }),
            depth: Some(DepthThumb { width: 2, height: 1, max_m: 6.0, data: vec![0, 128], mm: vec![0, 3000] }),
            ..Default::default()
        }
    }

    #[tokio::test]
    async fn a_recording_holds_every_topic_in_foxglove_schemas_and_survives_the_close() {
        let dir = tempfile::tempdir().unwrap();
        let b = FoxgloveBridge::start(None, Some(dir.path())).await.unwrap();
        assert_eq!(b.server_port(), None);
        let path = b.recording_path().unwrap();
        for _ in 0..3 {
            b.frame("r1", &view());
        }
        b.shutdown().await.unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let summary = mcap::Summary::read(&bytes).unwrap().expect("summary");
        let counts = &summary.stats.as_ref().unwrap().channel_message_counts;
        let mut topics: Vec<(String, String, u64)> =
            summary.channels.values().map(|c| (c.topic.clone(), c.schema.as_ref().unwrap().name.clone(), counts.get(&c.id).copied().unwrap_or(0))).collect();
        topics.sort();
        assert_eq!(
            topics,
            [
                ("/r1/cloud".into(), "foxglove.PointCloud".into(), 3),
                ("/r1/depth".into(), "foxglove.RawImage".into(), 3),
                ("/r1/scene".into(), "foxglove.SceneUpdate".into(), 3),
                // odom → base_link and base_link → camera, each frame.
                ("/tf".into(), "foxglove.FrameTransform".into(), 6),
            ]
        );
        // A second bridge on the same folder starts a new file, never overwriting.
        let b2 = FoxgloveBridge::start(None, Some(dir.path())).await.unwrap();
        assert_ne!(b2.recording_path().unwrap(), path);
        b2.shutdown().await.unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), bytes);
    }

    #[tokio::test]
    async fn off_loopback_is_refused_and_a_bad_folder_is_named() {
        let e = FoxgloveBridge::start(Some("0.0.0.0:0".parse().unwrap()), None).await.err().unwrap();
        assert!(e.to_string().contains("not loopback"), "{e}");
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("a-file");
        std::fs::write(&file, "x").unwrap();
        let e = FoxgloveBridge::start(None, Some(&file)).await.err().unwrap();
        assert!(e.to_string().contains("a-file"), "{e}");
        assert!(FoxgloveConfig { enabled: true, listen: "10.0.0.1:8765".parse().unwrap() }.validate().is_err());
        FoxgloveConfig::default().validate().unwrap();
    }
}
