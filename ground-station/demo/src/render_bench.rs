//! `--bench-render N`: the virtual camera's cost per frame.

use std::time::Instant;

use protocol::messages::Twist;
use rover_demo::closed_loop::percentile;
use rover_sim::render::NoiseParams;
use rover_sim::world::World;
use rover_sim::{Sim, SimCameraConfig, SimConfig, SimTiming};

/// Renders `n` frames of `world` from the start pose at 848×480 and 424×240 and prints the median ms/frame.
pub fn bench_render(world: &World, n: u32, fps: f32, noise: bool) -> anyhow::Result<()> {
    for (w, h) in [(848u32, 480u32), (424, 240)] {
        let cfg = SimConfig {
            camera: SimCameraConfig {
                width: w,
                height: h,
                fps,
                noise: NoiseParams { enabled: noise, ..NoiseParams::default() },
                ..Default::default()
            },
            timing: SimTiming { lockstep: false, ..Default::default() },
            ..Default::default()
        };
        let mut sim = Sim::new(world.clone(), cfg)?;
        let (mut d, mut l) = (Vec::new(), Vec::new());
        let mut times = Vec::with_capacity(n as usize);
        let cpu0 = thread_cpu_ns();
        for _ in 0..n {
            // Move a little each frame so every frame is a new view (and new noise).
            sim.advance(1.0 / fps as f64, Twist { linear_mps: 0.3, angular_radps: 0.2 });
            let t = Instant::now();
            sim.render(&mut d, &mut l);
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
        // CPU time of this thread, so other processes on a busy host do not count.
        let cpu_ms = match (cpu0, thread_cpu_ns()) {
            (Some(a), Some(b)) => format!(", {:.2} ms CPU/frame", (b - a) as f64 / 1e6 / n as f64),
            _ => String::new(),
        };
        times.sort_by(|a, b| a.total_cmp(b));
        println!(
            "render {}x{} world {}{}: median {:.2} ms/frame, p90 {:.2} ms{cpu_ms} over {} frames ({:.0} fps on one core)",
            w,
            h,
            world.name,
            if noise { "" } else { " (no noise)" },
            percentile(&times, 0.5),
            percentile(&times, 0.9),
            n,
            1e3 / percentile(&times, 0.5)
        );
    }
    Ok(())
}

/// CPU time this thread has run (ns), from Linux's schedstat; None elsewhere.
fn thread_cpu_ns() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    s.split_whitespace().next()?.parse().ok()
}

