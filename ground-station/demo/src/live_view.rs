//! The live terminal view: a top-down map redrawn in place, or plain status
//! lines once a second when stdout is not a terminal.

use std::io::Write;
use std::time::{Duration, Instant};

use rover_demo::Snapshot;
use rover_sim::world::{Prim, PrimKind};

/// The live terminal view: a top-down map redrawn in place, or plain lines when stdout is not a terminal.
pub struct LiveView {
    tty: bool,
    last_line: Instant,
    started: bool,
}

impl LiveView {
    pub fn new(tty: bool) -> Self {
        LiveView { tty, last_line: Instant::now() - Duration::from_secs(10), started: false }
    }

    pub fn draw(&mut self, s: &Snapshot) {
        let status = status_line(s);
        if !self.tty {
            if self.last_line.elapsed() >= Duration::from_secs(1) {
                self.last_line = Instant::now();
                println!("{status}");
            }
            return;
        }
        let (cols, rows) = crossterm::terminal::size().unwrap_or((100, 32));
        let map = draw_map(s, (cols as usize).clamp(20, 160), (rows as usize).saturating_sub(5).clamp(8, 60));
        let mut out = std::io::stdout().lock();
        if !self.started {
            let _ = crossterm::execute!(out, crossterm::terminal::Clear(crossterm::terminal::ClearType::All), crossterm::cursor::Hide);
            self.started = true;
        }
        let _ = crossterm::execute!(out, crossterm::cursor::MoveTo(0, 0));
        let dashboard = s.dashboard.map(|a| format!(" — dashboard http://{a}/")).unwrap_or_default();
        let _ = writeln!(out, "rover-demo — {} — {}{dashboard}\x1b[K", s.world.name, s.world.description);
        for line in map {
            let _ = writeln!(out, "{line}\x1b[K");
        }
        let _ = writeln!(out, "{status}\x1b[K");
        let _ = writeln!(out, "@ rover  # obstacle  ~ drop-off  * detected  . path  G goal\x1b[K");
        let _ = out.flush();
    }

    pub fn finish(&mut self) {
        if self.tty && self.started {
            let _ = crossterm::execute!(std::io::stdout(), crossterm::cursor::Show);
        }
    }
}

fn status_line(s: &Snapshot) -> String {
    let plan = s.plan.map(|p| format!("{:?}", p.reason)).unwrap_or_else(|| "-".into());
    let ms = |v: f64| if v.is_finite() { format!("{v:5.1}") } else { "    -".into() };
    format!(
        "t {:5.1} s  fps {:4.1}  latency p50 {} ms p99 {} ms  cmd v {:+.2} m/s w {:+.2} rad/s ({plan})  collisions {}  min clearance {:.2} m{}",
        s.stats.sim_time_s,
        s.fps,
        ms(s.latency.p50),
        ms(s.latency.p99),
        s.applied.linear_mps,
        s.applied.angular_radps,
        s.stats.collisions,
        if s.stats.min_clearance_m.is_finite() { s.stats.min_clearance_m } else { 0.0 },
        if s.stats.reached_goal { "  GOAL" } else { "" }
    )
}

fn inside(p: &Prim, x: f32, y: f32) -> bool {
    let (dx, dy) = (x - p.cx, y - p.cy);
    match p.kind {
        PrimKind::Box { hx, hy } => {
            let (s, c) = p.yaw.sin_cos();
            (c * dx + s * dy).abs() <= hx && (-s * dx + c * dy).abs() <= hy
        }
        PrimKind::Cylinder { r } => dx * dx + dy * dy <= r * r,
    }
}

/// The top-down map: world x to the right, y up; a character is twice as tall as wide.
fn draw_map(s: &Snapshot, cols: usize, rows: usize) -> Vec<String> {
    let w = s.world;
    let mut lo = [w.start.x.min(w.goal.x), w.start.y.min(w.goal.y)];
    let mut hi = [w.start.x.max(w.goal.x), w.start.y.max(w.goal.y)];
    for p in s.prims {
        let r = p.bounding_radius_xy();
        // Long walls would stretch the map: only their part near the course counts.
        lo = [lo[0].min(p.cx - r).max(w.start.x.min(w.goal.x) - 3.0), lo[1].min(p.cy - r).max(w.start.y.min(w.goal.y) - 3.0)];
        hi = [hi[0].max(p.cx + r).min(w.start.x.max(w.goal.x) + 3.0), hi[1].max(p.cy + r).min(w.start.y.max(w.goal.y) + 3.0)];
    }
    lo = [lo[0] - 0.5, lo[1] - 0.5];
    hi = [hi[0] + 0.5, hi[1] + 0.5];
    let cell = ((hi[0] - lo[0]) / cols as f32).max((hi[1] - lo[1]) / (2.0 * rows as f32)).max(0.02);
    let to_cell = |x: f32, y: f32| -> Option<(usize, usize)> {
        let c = ((x - lo[0]) / cell).floor();
        let r = ((hi[1] - y) / (2.0 * cell)).floor();
        (c >= 0.0 && r >= 0.0 && (c as usize) < cols && (r as usize) < rows).then_some((r as usize, c as usize))
    };
    let mut grid = vec![vec![' '; cols]; rows];
    for (r, row) in grid.iter_mut().enumerate() {
        for (c, ch) in row.iter_mut().enumerate() {
            let x = lo[0] + (c as f32 + 0.5) * cell;
            let y = hi[1] - (r as f32 + 0.5) * 2.0 * cell;
            if w.hole_at(x, y).is_some() {
                *ch = '~';
            }
            if s.prims.iter().any(|p| inside(p, x, y)) {
                *ch = '#';
            }
        }
    }
    for p in s.trail {
        if let Some((r, c)) = to_cell(p[0], p[1]) {
            if grid[r][c] == ' ' {
                grid[r][c] = '.';
            }
        }
    }
    for (c, _) in s.detected {
        if let Some((r, cc)) = to_cell(c[0], c[1]) {
            grid[r][cc] = '*';
        }
    }
    if let Some((r, c)) = to_cell(w.goal.x, w.goal.y) {
        grid[r][c] = 'G';
    }
    if let Some((r, c)) = to_cell(s.pose.x_m, s.pose.y_m) {
        grid[r][c] = '@';
        // The heading, one cell ahead.
        let arrows = ['→', '↗', '↑', '↖', '←', '↙', '↓', '↘'];
        let k = ((s.pose.yaw_rad.rem_euclid(std::f32::consts::TAU) / std::f32::consts::FRAC_PI_4).round() as usize) % 8;
        let (dx, dy) = s.pose.yaw_rad.sin_cos();
        if let Some((r2, c2)) = to_cell(s.pose.x_m + dy * cell * 1.5, s.pose.y_m + dx * cell * 3.0) {
            if (r2, c2) != (r, c) {
                grid[r2][c2] = arrows[k];
            }
        }
    }
    grid.into_iter().map(|r| r.into_iter().collect()).collect()
}
