//! Intel RealSense D435 (live) and librealsense recordings (.bag / .db3) as a frame
//! source, through realsense-rust (feature `realsense`).
//!
//! The pipeline is driven through librealsense's C API (realsense-sys) where
//! realsense-rust does not reach: playback pacing (`rs2_playback_device_set_real_time`,
//! so a recording replays as fast as the caller takes frames, none dropped) and
//! sensor options (emitter, visual preset). Frames are handled with
//! realsense-rust's safe types, and its post-processing blocks (decimation,
//! spatial, temporal, hole filling; all off by default) run on each depth frame.
//!
//! Watchdog: if no frame arrives within `timeout_ms`, `next_frame` returns
//! [`SourceError::Stalled`] and the next call restarts the pipeline; the
//! caller keeps the rover stopped until frames flow again.

use std::ffi::{CStr, CString};
use std::ptr::{self, NonNull};
use std::time::Duration;

use protocol::camera::{DepthImage, Distortion, Intrinsics};
use realsense_rust::frame::{CompositeFrame, DepthFrame, FrameEx};
use realsense_rust::processing_blocks::{
    decimation::Decimation, hole_filling::HoleFillingFilter, spatial_filter::SpatialFilter,
    temporal_filter::TemporalFilter,
};
use realsense_sys as sys;

use super::{Frame, FrameSource, SourceError, SourceInfo};

pub use super::realsense_params::{PostProcessing, RealsenseParams};

/// Turns a librealsense error out-parameter into a message (and frees it).
fn take_error(err: *mut sys::rs2_error) -> Option<String> {
    if err.is_null() {
        return None;
    }
    // SAFETY: a non-null rs2_error comes from librealsense and is freed exactly once here.
    unsafe {
        let msg = sys::rs2_get_error_message(err);
        let s = if msg.is_null() {
            "unknown librealsense error".to_string()
        } else {
            CStr::from_ptr(msg).to_string_lossy().into_owned()
        };
        sys::rs2_free_error(err);
        Some(s)
    }
}

fn check(what: &str, err: *mut sys::rs2_error) -> Result<(), SourceError> {
    match take_error(err) {
        Some(m) => Err(SourceError::Device(format!("{what}: {m}"))),
        None => Ok(()),
    }
}

/// A running librealsense pipeline (context, config, pipeline, profile), freed on drop.
struct Pipeline {
    ctx: *mut sys::rs2_context,
    pipe: *mut sys::rs2_pipeline,
    profile: *mut sys::rs2_pipeline_profile,
    device: *mut sys::rs2_device,
    playback: bool,
}

// SAFETY: librealsense objects may be used from any thread; we never share them between threads.
unsafe impl Send for Pipeline {}

impl Pipeline {
    fn start(p: &RealsenseParams) -> Result<Pipeline, SourceError> {
        let mut me = Pipeline {
            ctx: ptr::null_mut(),
            pipe: ptr::null_mut(),
            profile: ptr::null_mut(),
            device: ptr::null_mut(),
            playback: p.playback_file.is_some(),
        };
        // SAFETY: plain librealsense C calls; every pointer is checked before use and owned by `me`.
        unsafe {
            let mut err = ptr::null_mut();
            me.ctx = sys::rs2_create_context(sys::RS2_API_VERSION as i32, &mut err);
            check("create context", err)?;
            me.pipe = sys::rs2_create_pipeline(me.ctx, &mut err);
            check("create pipeline", err)?;
            let cfg = sys::rs2_create_config(&mut err);
            check("create config", err)?;
            let r = (|| {
                if let Some(file) = &p.playback_file {
                    let c = CString::new(file.to_string_lossy().as_bytes()).map_err(|_| {
                        SourceError::Input {
                            path: file.display().to_string(),
                            detail: "path has a NUL byte".into(),
                        }
                    })?;
                    sys::rs2_config_enable_device_from_file_repeat_option(
                        cfg,
                        c.as_ptr(),
                        0,
                        &mut err,
                    );
                    check("open recording", err)?;
                } else {
                    sys::rs2_config_enable_stream(
                        cfg,
                        sys::rs2_stream_RS2_STREAM_DEPTH,
                        -1,
                        p.width as i32,
                        p.height as i32,
                        sys::rs2_format_RS2_FORMAT_Z16,
                        p.fps as i32,
                        &mut err,
                    );
                    check("enable depth stream", err)?;
                }
                me.profile = sys::rs2_pipeline_start_with_config(me.pipe, cfg, &mut err);
                check("start pipeline (is the camera plugged in?)", err)
            })();
            sys::rs2_delete_config(cfg);
            r?;
            me.device = sys::rs2_pipeline_profile_get_device(me.profile, &mut err);
            check("get device", err)?;
            if me.playback {
                sys::rs2_playback_device_set_real_time(me.device, p.real_time as i32, &mut err);
                check("set playback pacing", err)?;
            } else {
                me.set_depth_options(p)?;
            }
        }
        Ok(me)
    }

    /// Applies emitter / preset / depth-unit options to the depth sensor.
    unsafe fn set_depth_options(&self, p: &RealsenseParams) -> Result<(), SourceError> {
        let mut err = ptr::null_mut();
        let list = sys::rs2_query_sensors(self.device, &mut err);
        check("query sensors", err)?;
        let n = sys::rs2_get_sensors_count(list, &mut err);
        check("count sensors", err)?;
        let mut result = Ok(());
        for i in 0..n {
            let s = sys::rs2_create_sensor(list, i, &mut err);
            if check("get sensor", err).is_err() || s.is_null() {
                continue;
            }
            let is_depth = sys::rs2_is_sensor_extendable_to(
                s,
                sys::rs2_extension_RS2_EXTENSION_DEPTH_SENSOR,
                &mut err,
            ) != 0;
            let _ = take_error(err);
            err = ptr::null_mut();
            if is_depth {
                let opts = s as *const sys::rs2_options;
                let set = |opt: sys::rs2_option, v: f32, name: &str| {
                    let mut e = ptr::null_mut();
                    if sys::rs2_supports_option(opts, opt, &mut e) == 0 {
                        let _ = take_error(e);
                        tracing::warn!("the depth sensor has no {name} option; ignored");
                        return Ok(());
                    }
                    sys::rs2_set_option(opts, opt, v, &mut e);
                    check(&format!("set {name} to {v}"), e)
                };
                if let Some(on) = p.emitter {
                    result = result.and(set(
                        sys::rs2_option_RS2_OPTION_EMITTER_ENABLED,
                        on as i32 as f32,
                        "emitter",
                    ));
                }
                if let Some(v) = p.visual_preset {
                    result = result.and(set(
                        sys::rs2_option_RS2_OPTION_VISUAL_PRESET,
                        v,
                        "visual preset",
                    ));
                }
                if let Some(mw) = p.laser_power_mw {
                    result = result.and(set(
                        sys::rs2_option_RS2_OPTION_LASER_POWER,
                        mw,
                        "laser power",
                    ));
                }
                if let Some(u) = p.depth_unit_m {
                    result = result.and(set(
                        sys::rs2_option_RS2_OPTION_DEPTH_UNITS,
                        u,
                        "depth units",
                    ));
                }
            }
            sys::rs2_delete_sensor(s);
        }
        sys::rs2_delete_sensor_list(list);
        result
    }

    /// Waits for the next frameset; `Ok(None)` on timeout.
    fn wait(&mut self, timeout_ms: u64) -> Result<Option<CompositeFrame>, SourceError> {
        // SAFETY: `pipe` is a started pipeline; a returned frame is owned by the CompositeFrame.
        unsafe {
            let mut err = ptr::null_mut();
            let mut frame = ptr::null_mut();
            let got = sys::rs2_pipeline_try_wait_for_frames(
                self.pipe,
                &mut frame,
                timeout_ms as u32,
                &mut err,
            );
            check("wait for frames", err)?;
            Ok(if got != 0 {
                NonNull::new(frame).map(CompositeFrame::from)
            } else {
                None
            })
        }
    }

    /// For a recording: whether playback reached its end.
    fn playback_finished(&self) -> bool {
        if !self.playback {
            return false;
        }
        // SAFETY: `device` is the pipeline's playback device.
        unsafe {
            let mut err = ptr::null_mut();
            let st = sys::rs2_playback_device_get_current_status(self.device, &mut err);
            take_error(err).is_none() && st == sys::rs2_playback_status_RS2_PLAYBACK_STATUS_STOPPED
        }
    }

    fn name(&self) -> String {
        // SAFETY: info strings are owned by the device and copied here.
        unsafe {
            let mut err = ptr::null_mut();
            let s = sys::rs2_get_device_info(
                self.device,
                sys::rs2_camera_info_RS2_CAMERA_INFO_NAME,
                &mut err,
            );
            if take_error(err).is_some() || s.is_null() {
                return "Intel RealSense".into();
            }
            CStr::from_ptr(s).to_string_lossy().into_owned()
        }
    }
}

impl Drop for Pipeline {
    fn drop(&mut self) {
        // SAFETY: each pointer was created by librealsense above and is released once.
        unsafe {
            let mut err = ptr::null_mut();
            if !self.profile.is_null() {
                sys::rs2_pipeline_stop(self.pipe, &mut err);
                let _ = take_error(err);
            }
            if !self.device.is_null() {
                sys::rs2_delete_device(self.device);
            }
            if !self.profile.is_null() {
                sys::rs2_delete_pipeline_profile(self.profile);
            }
            if !self.pipe.is_null() {
                sys::rs2_delete_pipeline(self.pipe);
            }
            if !self.ctx.is_null() {
                sys::rs2_delete_context(self.ctx);
            }
        }
    }
}

/// Post-processing blocks, created once.
struct Filters {
    decimation: Option<Decimation>,
    spatial: Option<SpatialFilter>,
    temporal: Option<TemporalFilter>,
    hole_filling: Option<HoleFillingFilter>,
}

// SAFETY: librealsense processing blocks and their queues are thread-safe C objects;
// the source owns them and uses them from one thread at a time (`&mut self`).
unsafe impl Send for Filters {}

fn block_err(e: impl std::fmt::Display) -> SourceError {
    SourceError::Device(format!("post-processing: {e}"))
}

impl Filters {
    fn new(p: &PostProcessing) -> Result<Filters, SourceError> {
        Ok(Filters {
            decimation: p
                .decimation
                .then(|| Decimation::new(1))
                .transpose()
                .map_err(block_err)?,
            spatial: p
                .spatial
                .then(|| SpatialFilter::new(1))
                .transpose()
                .map_err(block_err)?,
            temporal: p
                .temporal
                .then(|| TemporalFilter::new(1))
                .transpose()
                .map_err(block_err)?,
            hole_filling: p
                .hole_filling
                .then(|| HoleFillingFilter::new(1))
                .transpose()
                .map_err(block_err)?,
        })
    }

    fn apply(&mut self, mut f: DepthFrame, timeout: Duration) -> Result<DepthFrame, SourceError> {
        // librealsense's recommended order: decimation, spatial, temporal, hole filling.
        if let Some(b) = &mut self.decimation {
            b.queue(f).map_err(block_err)?;
            f = b.wait(timeout).map_err(block_err)?;
        }
        if let Some(b) = &mut self.spatial {
            b.queue(f).map_err(block_err)?;
            f = b.wait(timeout).map_err(block_err)?;
        }
        if let Some(b) = &mut self.temporal {
            b.queue(f).map_err(block_err)?;
            f = b.wait(timeout).map_err(block_err)?;
        }
        if let Some(b) = &mut self.hole_filling {
            b.queue(f).map_err(block_err)?;
            f = b.wait(timeout).map_err(block_err)?;
        }
        Ok(f)
    }
}

/// The D435 (or a librealsense recording) as a [`FrameSource`].
pub struct RealsenseSource {
    params: RealsenseParams,
    pipeline: Option<Pipeline>,
    filters: Filters,
    info: SourceInfo,
    next_seq: u64,
    first_ts_ms: Option<f64>,
    restarts: u32,
    /// The frame taken by `open`, delivered by the first `next_frame`.
    pending: Option<Frame>,
}

impl RealsenseSource {
    /// Starts the camera (or opens the recording) and waits for its first frame's intrinsics.
    pub fn open(params: RealsenseParams) -> Result<Self, SourceError> {
        params.validate().map_err(|e| SourceError::Device(format!("realsense parameters: {e}")))?;
        if let Some(f) = &params.playback_file {
            if !f.is_file() {
                return Err(SourceError::Input { path: f.display().to_string(), detail: "no such recording".into() });
            }
        }
        let pipeline = Pipeline::start(&params)?;
        let camera_model = pipeline.name();
        let intrinsics = Intrinsics::d435_848x480();
        let info = SourceInfo {
            camera_model,
            intrinsics: Intrinsics {
                width: params.width,
                height: params.height,
                ..intrinsics
            },
            extrinsics: params.extrinsics,
            depth_unit_m: params.depth_unit_m.unwrap_or(0.001),
            fps: Some(params.fps as f32),
        };
        let filters = Filters::new(&params.post)?;
        let mut src = RealsenseSource {
            params,
            pipeline: Some(pipeline),
            filters,
            info,
            next_seq: 0,
            first_ts_ms: None,
            restarts: 0,
            pending: None,
        };
        // Take the first frame now: its stream gives the real intrinsics and depth unit for
        // `info()` (Hello, recording headers), and a camera that delivers nothing fails here.
        match src.next_frame()? {
            Some(f) => src.pending = Some(f),
            None => {
                return Err(SourceError::Device(
                    "the recording holds no depth frames".into(),
                ))
            }
        }
        Ok(src)
    }

    /// How many times the watchdog restarted the pipeline.
    pub fn restarts(&self) -> u32 {
        self.restarts
    }

    fn convert(&mut self, f: DepthFrame) -> Result<Frame, SourceError> {
        let (w, h, stride) = (f.width(), f.height(), f.stride());
        let intr = f
            .stream_profile()
            .intrinsics()
            .map_err(|e| SourceError::Device(format!("intrinsics: {e}")))?;
        let raw = intr.0;
        let model = match raw.model {
            m if m == sys::rs2_distortion_RS2_DISTORTION_NONE => Distortion::None,
            m if m == sys::rs2_distortion_RS2_DISTORTION_BROWN_CONRADY => Distortion::BrownConrady,
            m if m == sys::rs2_distortion_RS2_DISTORTION_INVERSE_BROWN_CONRADY => {
                Distortion::InverseBrownConrady
            }
            m => {
                tracing::warn!("depth distortion model {m} is not supported; treating it as none");
                Distortion::None
            }
        };
        let intrinsics = Intrinsics {
            width: w as u32,
            height: h as u32,
            fx: raw.fx,
            fy: raw.fy,
            ppx: raw.ppx,
            ppy: raw.ppy,
            model,
            coeffs: raw.coeffs,
        };
        intrinsics
            .validate()
            .map_err(|e| SourceError::Device(format!("camera intrinsics: {e}")))?;
        let unit = f
            .depth_units()
            .ok()
            .filter(|u| *u > 0.0 && u.is_finite())
            .unwrap_or(self.info.depth_unit_m);
        if f.get_data_size() < stride * h || stride < 2 * w {
            return Err(SourceError::Device(format!(
                "depth frame of {} bytes is too small for {w}x{h} (stride {stride})",
                f.get_data_size()
            )));
        }
        // SAFETY: the frame's buffer holds `get_data_size()` ≥ stride·height bytes (checked above)
        // and lives as long as `f`.
        let bytes = unsafe {
            std::slice::from_raw_parts(f.get_data() as *const _ as *const u8, stride * h)
        };
        let mut data = Vec::with_capacity(w * h);
        for row in bytes.chunks_exact(stride) {
            data.extend(
                row[..2 * w]
                    .chunks_exact(2)
                    .map(|c| u16::from_le_bytes([c[0], c[1]])),
            );
        }
        // Capture time: the camera's timestamp (ms) relative to the first frame, so replays and
        // live runs both start at 0 and keep the camera's own spacing.
        let ts = f.timestamp();
        let t0 = *self.first_ts_ms.get_or_insert(ts);
        let capture_us = ((ts - t0).max(0.0) * 1000.0).round() as u64;
        let seq = self.next_seq;
        self.next_seq += 1;
        self.info.intrinsics = intrinsics;
        self.info.depth_unit_m = unit;
        Ok(Frame {
            sequence: seq,
            capture_us,
            intrinsics,
            extrinsics: self.params.extrinsics,
            depth: DepthImage {
                width: w as u32,
                height: h as u32,
                depth_unit_m: unit,
                data,
            },
            odometry: None,
        })
    }
}

impl FrameSource for RealsenseSource {
    fn info(&self) -> SourceInfo {
        self.info.clone()
    }

    fn next_frame(&mut self) -> Result<Option<Frame>, SourceError> {
        if let Some(f) = self.pending.take() {
            return Ok(Some(f));
        }
        if self.pipeline.is_none() {
            // Watchdog restart after a stall (or a failed restart): a fresh pipeline.
            tracing::warn!("restarting the realsense pipeline");
            self.restarts += 1;
            self.pipeline = Some(Pipeline::start(&self.params)?);
        }
        let timeout = self.params.timeout_ms;
        let pipe = self.pipeline.as_mut().expect("started above");
        let mut idle = 0;
        let set = loop {
            match pipe.wait(timeout) {
                Ok(Some(set)) => break set,
                // A recording: the end, or a gap in it (real-time playback waits out gaps).
                Ok(None) if pipe.playback => {
                    if pipe.playback_finished() {
                        return Ok(None);
                    }
                    idle += 1;
                    if idle >= 10 {
                        tracing::warn!(
                            "recording delivered nothing for {} ms; treating it as ended",
                            10 * timeout
                        );
                        return Ok(None);
                    }
                }
                Ok(None) => {
                    self.pipeline = None;
                    return Err(SourceError::Stalled {
                        timeout_ms: timeout,
                        detail: "Frame didn't arrive (camera stalled or unplugged); restarting the pipeline".into(),
                    });
                }
                Err(e) => {
                    self.pipeline = None;
                    return Err(e);
                }
            }
        };
        let Some(depth) = set.frames_of_type::<DepthFrame>().into_iter().next() else {
            return Err(SourceError::Device("frameset without a depth frame".into()));
        };
        let depth = self.filters.apply(depth, Duration::from_millis(timeout))?;
        self.convert(depth).map(Some)
    }
}
