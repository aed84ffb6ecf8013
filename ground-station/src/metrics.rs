//! Prometheus metrics of the link, per rover (label `rover`), served as
//! `/metrics` on the dashboard's port.
//!
//! The link calls the functions here; they record through the `metrics`
//! facade and cost next to nothing until [`install`] sets the Prometheus
//! recorder (process-wide: one per process, however many servers run in it).
//! Latencies and stage times are summaries with quantiles over a sliding window.

use std::sync::OnceLock;
use std::time::Duration;

use metrics::{counter, gauge, histogram};
use metrics_exporter_prometheus::{PrometheusBuilder, PrometheusHandle};
use protocol::messages::{DriveState, Telemetry};

use crate::link::FrameRecord;
use crate::view::FrameView;

static HANDLE: OnceLock<Result<PrometheusHandle, String>> = OnceLock::new();

/// Sets the process's Prometheus recorder (once; later calls return the same
/// handle). Fails when another recorder was set first.
pub fn install() -> Result<PrometheusHandle, String> {
    HANDLE
        .get_or_init(|| {
            let h = PrometheusBuilder::new()
                .set_quantiles(&[0.5, 0.9, 0.99, 1.0])
                .and_then(|b| b.upkeep_timeout(Duration::from_secs(5)).install_recorder())
                .map_err(|e| format!("prometheus recorder: {e}"))?;
            describe();
            // Samples collect until drained: drain them even if nobody scrapes.
            let upkeep = h.clone();
            std::thread::Builder::new()
                .name("metrics-upkeep".into())
                .spawn(move || loop {
                    std::thread::sleep(Duration::from_secs(5));
                    upkeep.run_upkeep();
                })
                .map_err(|e| format!("metrics upkeep thread: {e}"))?;
            Ok(h)
        })
        .clone()
}

fn describe() {
    use metrics::{describe_counter, describe_gauge, describe_histogram, Unit};
    describe_counter!("station_frames_received_total", "Whole frames received from the rover");
    describe_counter!("station_frames_processed_total", "Frames the pipeline and planner processed");
    describe_counter!("station_frames_skipped_total", "Frames received but not processed (stale, superseded, failed)");
    describe_counter!("station_frame_bytes_total", Unit::Bytes, "Frame payload bytes received");
    describe_counter!("station_watchdog_stops_total", "Watchdog stops the rover reported");
    describe_histogram!("station_capture_to_command_seconds", Unit::Seconds, "Capture on the rover to command issued");
    describe_histogram!("station_processing_seconds", Unit::Seconds, "Time in the processor per frame");
    describe_histogram!("station_stage_seconds", Unit::Seconds, "Time per pipeline stage (label stage)");
    describe_gauge!("station_degradation_level", "The rover's degradation level (0 = best)");
    describe_gauge!("station_rtt_seconds", Unit::Seconds, "Round-trip time the rover measures");
    describe_gauge!("station_rover_driving", "1 while the rover reports it is driving");
}

pub(crate) fn frame_received(rover: &str, bytes: usize) {
    counter!("station_frames_received_total", "rover" => rover.to_string()).increment(1);
    counter!("station_frame_bytes_total", "rover" => rover.to_string()).increment(bytes as u64);
}

pub(crate) fn frame_skipped(rover: &str) {
    counter!("station_frames_skipped_total", "rover" => rover.to_string()).increment(1);
}

pub(crate) fn frame_processed(rover: &str, rec: &FrameRecord, view: Option<&FrameView>) {
    counter!("station_frames_processed_total", "rover" => rover.to_string()).increment(1);
    if let Some(ms) = rec.capture_to_command_ms {
        histogram!("station_capture_to_command_seconds", "rover" => rover.to_string()).record(ms / 1000.0);
    }
    histogram!("station_processing_seconds", "rover" => rover.to_string()).record(rec.processing_ms / 1000.0);
    if let Some(v) = view {
        for (stage, ms) in [("pipeline", v.stage_ms.pipeline), ("tracking", v.stage_ms.tracking), ("total", v.stage_ms.total)] {
            histogram!("station_stage_seconds", "rover" => rover.to_string(), "stage" => stage).record(ms / 1000.0);
        }
    }
}

pub(crate) fn telemetry(rover: &str, t: &Telemetry) {
    gauge!("station_degradation_level", "rover" => rover.to_string()).set(t.degradation_level as f64);
    gauge!("station_rtt_seconds", "rover" => rover.to_string()).set(t.link.rtt_us as f64 * 1e-6);
    gauge!("station_rover_driving", "rover" => rover.to_string()).set(if t.drive_state == DriveState::Driving { 1.0 } else { 0.0 });
}

pub(crate) fn watchdog_stop(rover: &str) {
    counter!("station_watchdog_stops_total", "rover" => rover.to_string()).increment(1);
}
