//! One rover's connection after its Hello: the reader tasks (control stream,
//! frame streams, datagrams rebuilt into frames), and the loop that feeds the
//! [`StationSession`] and carries out what it decides — the frame the
//! processor takes (on a blocking thread), commands, pings, arrival reports.

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;

use link_io::control::{send_datagram_or_control, spawn_control_writer, spawn_record_reader, Record, RecordStream, StreamEnd};
use protocol::frame_fec::FrameAssembler;
use protocol::messages::{CloudFrame, Hello, RoverMessage, StationMessage};
use protocol::session::{answer_ping, FrameJob, JobOutcome, Skipped, StationSession};
use protocol::wire;
use tokio::sync::{mpsc, watch};
use tokio::task::JoinHandle;

use super::{FrameRecord, ServerEvent, Shared};
use crate::live::RoverLive;
use crate::metrics;
use crate::processor::{Decision, FrameContext, FrameProcessor, ProcessError};

/// A status line per rover this often (fps, p99, loss, level, obstacles).
const STATUS_LINE_INTERVAL: Duration = Duration::from_secs(5);

/// Messages from a connection's reader tasks to its main loop.
enum Inbound {
    Frame(CloudFrame, u64),
    Control(RoverMessage),
    Malformed(String),
}

pub(super) async fn read_hello(control: &mut RecordStream) -> Result<Hello, String> {
    let rec = control.next_record().await.map_err(|e| match e {
        StreamEnd::Finished => "control stream ended before Hello".to_string(),
        e => e.to_string(),
    })?;
    match wire::decode_rover(&rec).map_err(|e| e.to_string())? {
        RoverMessage::Hello(h) => Ok(h),
        _ => Err("first message is not Hello".into()),
    }
}

/// Output of one processing job on the blocking pool (no result: the frame
/// had gone stale by the time the blocking thread got to it).
type Job = JoinHandle<(Box<dyn FrameProcessor>, CloudFrame, u64, u64, Option<Result<Decision, ProcessError>>)>;

pub(super) async fn run_connection(
    conn: &quinn::Connection,
    control_send: quinn::SendStream,
    control_recv: RecordStream,
    mut session: StationSession,
    hello: Hello,
    shared: &Arc<Shared>,
    stop: &mut watch::Receiver<bool>,
    mut live: RoverLive,
) -> String {
    let clock = shared.clock;
    let rover_id = hello.rover_id.clone();
    let (in_tx, mut in_rx) = mpsc::channel::<Inbound>(64);
    // Control-stream writer: bounded; a rover that stops reading loses messages, not the server.
    let (ctl_tx, writer) = spawn_control_writer(control_send);
    let ctl_reader = spawn_record_reader(control_recv, wire::decode_rover, in_tx.clone(), |r| match r {
        Record::Message(m) => Some(Inbound::Control(m)),
        Record::Malformed(e) => Some(Inbound::Malformed(format!("control stream: {e}"))),
        // Framing is lost: nothing after this can be trusted.
        Record::End(StreamEnd::Framing(e)) => Some(Inbound::Malformed(format!("control stream framing: {e}"))),
        Record::End(_) => None,
    });
    // Frame streams: one task per stream (quinn caps concurrent streams at max_frame_streams).
    let frames = {
        let tx = in_tx.clone();
        let conn = conn.clone();
        // A stream that is still arriving this long after it opened is abandoned; a
        // frame that completes but is older than max_frame_age_ms is skipped by
        // the session, so this only bounds resources, never freshness.
        let read_timeout = Duration::from_millis(shared.config.session.max_frame_age_ms.max(1000));
        tokio::spawn(async move {
            while let Ok(mut s) = conn.accept_uni().await {
                let tx = tx.clone();
                tokio::spawn(async move {
                    let m = match tokio::time::timeout(read_timeout, s.read_to_end(wire::MAX_FRAME_MESSAGE)).await {
                        Ok(Ok(bytes)) => match wire::decode_frame_stream(&bytes) {
                            Ok(f) => Inbound::Frame(f, clock.now_us()),
                            Err(e) => Inbound::Malformed(format!("frame stream: {e}")),
                        },
                        // A reset stream is the rover dropping a late frame: normal.
                        Ok(Err(quinn::ReadToEndError::Read(quinn::ReadError::Reset(_)))) => return,
                        Ok(Err(e)) => Inbound::Malformed(format!("frame stream: {e}")),
                        Err(_) => {
                            let _ = s.stop(0u32.into());
                            return;
                        }
                    };
                    let _ = tx.send(m).await;
                });
            }
        })
    };
    let datagrams = {
        let tx = in_tx.clone();
        let conn = conn.clone();
        let stats = shared.stats.clone();
        tokio::spawn(async move {
            let mut assembler = FrameAssembler::default();
            while let Ok(d) = conn.read_datagram().await {
                let m = match wire::decode_rover(&d) {
                    Ok(RoverMessage::FrameChunk(c)) => {
                        let before = assembler.stats();
                        let r = assembler.push(c);
                        let after = assembler.stats();
                        stats.frames_recovered.fetch_add(after.frames_recovered - before.frames_recovered, Ordering::Relaxed);
                        stats.frames_incomplete.fetch_add(after.frames_abandoned - before.frames_abandoned, Ordering::Relaxed);
                        match r {
                            Ok(None) => continue,
                            Ok(Some(bytes)) => match wire::decode_frame_stream(&bytes) {
                                Ok(f) => Inbound::Frame(f, clock.now_us()),
                                Err(e) => Inbound::Malformed(format!("datagram frame: {e}")),
                            },
                            Err(e) => Inbound::Malformed(format!("datagram: {e}")),
                        }
                    }
                    Ok(RoverMessage::Hello(_)) | Ok(RoverMessage::Frame(_)) => Inbound::Malformed("datagram: unexpected message kind".into()),
                    Ok(m) => Inbound::Control(m),
                    Err(e) => Inbound::Malformed(format!("datagram: {e}")),
                };
                if tx.send(m).await.is_err() {
                    return;
                }
            }
        })
    };
    drop(in_tx);

    let send_station = |msg: &StationMessage| {
        let bytes = wire::encode_station(msg).expect("station messages are small");
        send_datagram_or_control(conn, &ctl_tx, bytes, msg.prefers_datagram());
    };

    let mut processor: Option<Box<dyn FrameProcessor>> = Some((shared.factory)(&hello));
    let mut job: Option<Job> = None;
    // The operator's wishes: the stop goes to the session at once, a goal to
    // the processor when it is next home.
    let operator = *live.operator.borrow_and_update();
    session.set_operator_stop(operator.stop, clock.now_us());
    let mut pending_goal = operator.goal;
    let mut status_line = tokio::time::interval(STATUS_LINE_INTERVAL);
    status_line.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    status_line.tick().await;
    let mut last_obstacles = 0usize;
    let reason = loop {
        let now = clock.now_us();
        if let (Some(p), Some(goal)) = (processor.as_mut(), pending_goal) {
            pending_goal = None;
            if !p.set_goal(goal.point()) {
                tracing::warn!(rover = %rover_id, "operator goal ignored: this processor plans without goals");
            }
        }
        // The session says which frame the free processor takes; the thread
        // only compares the start time with the deadline it was given.
        if let Some(FrameJob { frame, received_us, latency_s, stale_at_us }) = session.poll_job(now) {
            let mut p = processor.take().expect("processor is home when no job runs");
            let ctx = FrameContext { hello: hello.clone(), latency_s };
            job = Some(tokio::task::spawn_blocking(move || {
                let start = clock.now_us();
                let r = (!stale_at_us.is_some_and(|d| start > d)).then(|| p.process(&frame, &ctx));
                (p, frame, received_us, start, r)
            }));
        }
        while let Some(Skipped { sequence, why }) = session.poll_skipped() {
            shared.stats.frames_skipped.fetch_add(1, Ordering::Relaxed);
            live.frame_skipped();
            metrics::frame_skipped(&rover_id);
            let why = why.to_string();
            tracing::debug!(rover = %rover_id, seq = sequence, %why, "frame skipped");
            let _ = shared.events.send(ServerEvent::FrameSkipped { rover_id: rover_id.clone(), frame_sequence: sequence, why });
        }
        if let Some(cmd) = session.poll_command(now) {
            send_station(&StationMessage::Steer(cmd));
            shared.stats.commands_sent.fetch_add(1, Ordering::Relaxed);
            live.command_sent();
        }
        if let Some(p) = session.poll_ping(now) {
            send_station(&StationMessage::Ping(p));
        }
        let wake = session.next_wakeup_us(now);
        let job_done = async {
            match job.as_mut() {
                Some(j) => j.await,
                None => std::future::pending().await,
            }
        };
        let operator_changed = async {
            if live.operator.changed().await.is_err() {
                std::future::pending::<()>().await;
            }
        };
        tokio::select! {
            _ = stop.changed() => break "station shutting down".to_string(),
            _ = operator_changed => {
                let op = *live.operator.borrow_and_update();
                session.set_operator_stop(op.stop, clock.now_us());
                if op.goal.is_some() {
                    pending_goal = op.goal;
                }
            }
            _ = status_line.tick() => {
                if let Some(s) = live.status() {
                    let l = &s.link;
                    tracing::info!(rover = %rover_id, fps = format!("{:.1}", l.fps), p99_ms = ?l.latency_p99_ms.map(|v| (v * 10.0).round() / 10.0),
                        loss_pct = ?l.loss_pct.map(|v| (v * 10.0).round() / 10.0), level = ?l.degradation_level, obstacles = last_obstacles,
                        drive = ?l.drive_state, operator_stop = s.operator_stop, "rover status");
                }
            }
            e = conn.closed() => break e.to_string(),
            _ = tokio::time::sleep_until(tokio::time::Instant::from_std(clock.instant_at(wake))) => {}
            r = job_done => {
                job = None;
                let (p, frame, rx_us, start_us, result) = match r {
                    Ok(v) => v,
                    Err(e) => break format!("processor panicked: {e}"),
                };
                processor = Some(p);
                let now = clock.now_us();
                let outcome = match &result {
                    None => JobOutcome::NotStarted,
                    Some(Ok(d)) => JobOutcome::Decided { twist: d.twist, reason: d.reason, obstacles: d.obstacles as u32 },
                    Some(Err(e)) => JobOutcome::Failed(e.to_string()),
                };
                if let Some((timing, cmd)) = session.on_job_done(frame.sequence, rx_us, outcome, now) {
                    // Timing first, then the command; the rover accounts latency
                    // whichever arrives first (the session repeats the command soon).
                    send_station(&StationMessage::FrameTiming(timing));
                    send_station(&StationMessage::Steer(cmd));
                    shared.stats.commands_sent.fetch_add(1, Ordering::Relaxed);
                    live.command_sent();
                }
                match result {
                    None => {}
                    Some(Ok(d)) => {
                        shared.stats.frames_processed.fetch_add(1, Ordering::Relaxed);
                        let capture_local = session.clock().to_local(frame.capture_us);
                        let ms = |us: u64| us as f64 / 1000.0;
                        let rec = FrameRecord {
                            rover_id: rover_id.clone(),
                            frame_sequence: frame.sequence,
                            capture_to_sent_ms: ms(frame.sent_us.saturating_sub(frame.capture_us)),
                            capture_to_received_ms: capture_local.map(|c| ms(rx_us.saturating_sub(c))),
                            capture_to_command_ms: capture_local.map(|c| ms(now.saturating_sub(c))),
                            processing_ms: ms(now.saturating_sub(start_us)),
                            received_to_command_ms: ms(now.saturating_sub(rx_us)),
                            twist: d.twist,
                            reason: d.reason,
                            obstacles: d.obstacles,
                            payload_bytes: frame.payload.len(),
                            width: frame.width,
                            height: frame.height,
                        };
                        tracing::debug!(rover = %rover_id, seq = frame.sequence, processing_ms = rec.processing_ms,
                            capture_to_command_ms = ?rec.capture_to_command_ms, reason = ?d.reason, "frame processed");
                        last_obstacles = d.obstacles;
                        metrics::frame_processed(&rover_id, &rec, d.view.as_deref());
                        live.frame_processed(rec.capture_to_received_ms, rec.capture_to_command_ms, d.view);
                        let _ = shared.events.send(ServerEvent::FrameProcessed(rec));
                    }
                    // The session answered it with a stop rather than repeat an old decision.
                    Some(Err(e)) => tracing::warn!(rover = %rover_id, seq = frame.sequence, error = %e, "processing failed"),
                }
            }
            m = in_rx.recv() => {
                let Some(m) = m else { break "connection tasks ended".to_string() };
                let now = clock.now_us();
                match m {
                    Inbound::Frame(frame, rx_us) => {
                        shared.stats.frames_received.fetch_add(1, Ordering::Relaxed);
                        live.frame_received(frame.payload.len());
                        metrics::frame_received(&rover_id, frame.payload.len());
                        if let Some(late) = session.offer_frame(frame, rx_us, now) {
                            send_station(&StationMessage::FrameTiming(late));
                        }
                    }
                    Inbound::Control(RoverMessage::Ping(p)) => send_station(&StationMessage::Pong(answer_ping(p, now))),
                    Inbound::Control(RoverMessage::Pong(p)) => {
                        if let Err(e) = session.on_pong(p, now) {
                            tracing::debug!(rover = %rover_id, error = %e, "pong ignored");
                        }
                    }
                    Inbound::Control(RoverMessage::Telemetry(t)) => {
                        if let Some(l) = t.last_latency {
                            tracing::debug!(rover = %rover_id, frame = l.frame_sequence,
                                capture_to_applied_ms = l.command_applied_us.saturating_sub(l.capture_us) as f64 / 1000.0,
                                "rover latency");
                        }
                        if live.telemetry(&t) {
                            tracing::warn!(rover = %rover_id, "rover reports a watchdog stop");
                            metrics::watchdog_stop(&rover_id);
                        }
                        metrics::telemetry(&rover_id, &t);
                        let _ = shared.events.send(ServerEvent::Telemetry { rover_id: rover_id.clone(), telemetry: t });
                    }
                    Inbound::Control(other) => {
                        let kind = match other { RoverMessage::Hello(_) => "duplicate Hello", _ => "frame on the control stream" };
                        if malformed(&mut session, shared, &rover_id, kind.into(), now) {
                            break "too many malformed messages".into();
                        }
                    }
                    Inbound::Malformed(detail) => {
                        if malformed(&mut session, shared, &rover_id, detail, now) {
                            break "too many malformed messages".into();
                        }
                    }
                }
            }
        }
    };
    conn.close(0u32.into(), reason.as_bytes());
    for t in [writer, ctl_reader, frames, datagrams] {
        t.abort();
    }
    if let Some(j) = job {
        // Let the processor finish on its thread; nothing waits for it.
        drop(j);
    }
    reason
}

fn malformed(session: &mut StationSession, shared: &Shared, rover_id: &str, detail: String, now: u64) -> bool {
    shared.stats.malformed.fetch_add(1, Ordering::Relaxed);
    tracing::debug!(rover = %rover_id, %detail, "malformed message");
    let _ = shared.events.send(ServerEvent::Malformed { rover_id: rover_id.to_string(), detail });
    session.on_malformed(now)
}
