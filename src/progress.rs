//! Progress of `gallop train` and `gallop eval`: a bar with ETA on a terminal, plain
//! periodic lines otherwise (logs, CI, containers). Log lines (tracing) go through
//! [`LogWriter`], which lifts the bar while it writes, so they never break it.
use indicatif::{ProgressBar, ProgressStyle};
use std::io::Write;
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// The bar on screen now, if any (one at a time: the process's one long task).
static ACTIVE: Mutex<Option<ProgressBar>> = Mutex::new(None);

/// How often a plain line is printed when stderr is not a terminal.
const PLAIN_EVERY: Duration = Duration::from_secs(10);

/// `stderr` for tracing: writes above the active bar instead of through it.
pub struct LogWriter;

impl Write for LogWriter {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let bar = ACTIVE.lock().ok().and_then(|b| b.clone());
        match bar {
            Some(bar) => bar.suspend(|| std::io::stderr().write_all(buf))?,
            None => std::io::stderr().write_all(buf)?,
        }
        Ok(buf.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        std::io::stderr().flush()
    }
}

/// One task's progress: `pos` of `total` units (iterations, simulated seconds).
pub struct Progress {
    what: &'static str,
    unit: &'static str,
    total: u64,
    start_pos: u64,
    started: Instant,
    bar: Option<ProgressBar>,
    last_plain: Option<Instant>,
}

impl Progress {
    /// Starts at `start` (a resumed run) of `total`.
    pub fn new(what: &'static str, unit: &'static str, total: u64, start: u64) -> Self {
        let bar = std::io::IsTerminal::is_terminal(&std::io::stderr()).then(|| {
            let b = ProgressBar::new(total);
            b.set_style(
                ProgressStyle::with_template(
                    "{elapsed_precise} [{bar:30}] {pos}/{len} ETA {eta} {msg}",
                )
                .expect("template")
                .progress_chars("=> "),
            );
            b.set_position(start);
            b
        });
        if let (Some(b), Ok(mut active)) = (&bar, ACTIVE.lock()) {
            *active = Some(b.clone());
        }
        Self { what, unit, total, start_pos: start, started: Instant::now(), bar, last_plain: None }
    }

    /// Moves to `pos` with `msg` (samples/s, the tracked score, ...).
    pub fn update(&mut self, pos: u64, msg: String) {
        if let Some(b) = &self.bar {
            b.set_position(pos);
            b.set_message(msg);
            return;
        }
        if self.last_plain.is_some_and(|t| t.elapsed() < PLAIN_EVERY) && pos < self.total {
            return;
        }
        self.last_plain = Some(Instant::now());
        let el = self.started.elapsed().as_secs_f64();
        let done = pos.saturating_sub(self.start_pos) as f64;
        let eta = if done > 0.0 {
            clock(el / done * self.total.saturating_sub(pos) as f64)
        } else {
            "-".into()
        };
        eprintln!(
            "{}: {pos}/{} {} | {} in, ETA {eta} {msg}",
            self.what,
            self.total,
            self.unit,
            clock(el)
        );
    }

    /// Leaves the bar (or a last line) on screen.
    pub fn finish(self) {
        if let Some(b) = &self.bar {
            b.finish();
        }
        if let Ok(mut active) = ACTIVE.lock() {
            *active = None;
        }
    }
}

/// Seconds as `1h02m`, `12m30s` or `45s`.
fn clock(s: f64) -> String {
    let s = s.max(0.0).round() as u64;
    match s {
        0..60 => format!("{s}s"),
        60..3600 => format!("{}m{:02}s", s / 60, s % 60),
        _ => format!("{}h{:02}m", s / 3600, s % 3600 / 60),
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn clock_reads_like_a_clock() {
        assert_eq!(super::clock(45.2), "45s");
        assert_eq!(super::clock(750.0), "12m30s");
        assert_eq!(super::clock(3720.0), "1h02m");
    }
}
