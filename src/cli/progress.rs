//! Progress for long commands on stderr: a bar on a terminal; elsewhere (a
//! log file, CI, a pipe) one plain line every few seconds with an ETA, so a
//! 20-minute `sweep reproduce` is not silent.

use std::io::IsTerminal;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

/// Seconds between plain progress lines (`SWEEP_PROGRESS_SECONDS`, default 5).
fn line_interval() -> Duration {
    std::env::var("SWEEP_PROGRESS_SECONDS")
        .ok()
        .and_then(|s| s.trim().parse::<f64>().ok())
        .filter(|s| s.is_finite() && *s >= 0.0)
        .map_or(Duration::from_secs(5), Duration::from_secs_f64)
}

struct Line {
    start: Instant,
    last: Option<Instant>,
    interval: Duration,
    message: String,
}

pub struct Meter {
    total: u64,
    /// What `total` counts ("updates", or "" for a per-mille fraction).
    unit: &'static str,
    bar: Option<ProgressBar>,
    line: Mutex<Line>,
}

impl Meter {
    pub fn new(total: u64, unit: &'static str, label: &str) -> Meter {
        let bar = std::io::stderr().is_terminal().then(|| {
            let bar = ProgressBar::with_draw_target(Some(total), ProgressDrawTarget::stderr());
            let template = if unit.is_empty() {
                "{msg} [{bar:40}] {percent}% {elapsed} eta {eta}".to_string()
            } else {
                format!("{{msg}} [{{bar:40}}] {{pos}}/{{len}} {unit} {{elapsed}} eta {{eta}}")
            };
            bar.set_style(ProgressStyle::with_template(&template).unwrap_or_else(|_| ProgressStyle::default_bar()));
            bar.set_message(label.to_string());
            bar
        });
        let line = Line { start: Instant::now(), last: None, interval: line_interval(), message: label.to_string() };
        Meter { total: total.max(1), unit, bar, line: Mutex::new(line) }
    }

    pub fn set_message(&self, message: String) {
        if let Some(bar) = &self.bar {
            bar.set_message(message);
        } else if let Ok(mut line) = self.line.lock() {
            line.message = message;
        }
    }

    pub fn set_position(&self, position: u64) {
        if let Some(bar) = &self.bar {
            bar.set_position(position);
            return;
        }
        let Ok(mut line) = self.line.lock() else { return };
        let now = Instant::now();
        if line.last.is_some_and(|last| now.duration_since(last) < line.interval) {
            return;
        }
        line.last = Some(now);
        let done = position.min(self.total);
        let elapsed = now.duration_since(line.start);
        let eta = match done {
            0 => "unknown".to_string(),
            _ => clock(elapsed.mul_f64((self.total - done) as f64 / done as f64)),
        };
        let percent = 100.0 * done as f64 / self.total as f64;
        let count =
            if self.unit.is_empty() { String::new() } else { format!(" ({done}/{} {})", self.total, self.unit) };
        eprintln!("{}: {percent:.1}%{count}, {} elapsed, eta {eta}", line.message, clock(elapsed));
    }

    pub fn finish(&self) {
        if let Some(bar) = &self.bar {
            bar.finish_and_clear();
        }
    }
}

/// `1h02m03s`, `4m05s` or `6s`.
fn clock(d: Duration) -> String {
    let s = d.as_secs();
    match (s / 3600, s / 60 % 60, s % 60) {
        (0, 0, s) => format!("{s}s"),
        (0, m, s) => format!("{m}m{s:02}s"),
        (h, m, s) => format!("{h}h{m:02}m{s:02}s"),
    }
}

#[cfg(test)]
mod tests {
    use super::clock;
    use std::time::Duration;

    #[test]
    fn clock_reads_like_a_stopwatch() {
        assert_eq!(clock(Duration::from_secs(6)), "6s");
        assert_eq!(clock(Duration::from_secs(245)), "4m05s");
        assert_eq!(clock(Duration::from_secs(3723)), "1h02m03s");
    }
}
