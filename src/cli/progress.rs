//! Progress on stderr: a bar on a terminal, and plain lines otherwise (a log
//! file, CI, a job scheduler), at every tenth of the work and at least every
//! 30 seconds, so that a run that is not watched still says how far it got.

use std::io::{IsTerminal, Write};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressStyle};

/// How often a plain line is written at most when the work moves slowly.
const PLAIN_EVERY: Duration = Duration::from_secs(30);

/// Progress of `len` units of work.
pub struct Progress {
    bar: ProgressBar,
    plain: Option<Mutex<Plain>>,
}

struct Plain {
    what: String,
    len: u64,
    pos: u64,
    message: String,
    start: Instant,
    last_line: Instant,
    last_tenth: u64,
}

impl Progress {
    /// A bar when stderr is a terminal, plain lines when not, nothing when quiet.
    pub fn new(len: u64, quiet: bool, what: &str) -> Self {
        Self::with_terminal(len, quiet, what, std::io::stderr().is_terminal())
    }

    fn with_terminal(len: u64, quiet: bool, what: &str, terminal: bool) -> Self {
        if quiet {
            return Self {
                bar: ProgressBar::hidden(),
                plain: None,
            };
        }
        if !terminal {
            let now = Instant::now();
            return Self {
                bar: ProgressBar::hidden(),
                plain: Some(Mutex::new(Plain {
                    what: what.to_string(),
                    len,
                    pos: 0,
                    message: String::new(),
                    start: now,
                    last_line: now,
                    last_tenth: 0,
                })),
            };
        }
        let bar = ProgressBar::new(len);
        if let Ok(style) =
            ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} {elapsed_precise} eta {eta}")
        {
            bar.set_style(style.progress_chars("=> "));
        }
        bar.set_message(what.to_string());
        Self { bar, plain: None }
    }

    pub fn inc(&self, by: u64) {
        self.bar.inc(by);
        self.plain_update(|p| p.pos += by);
    }

    pub fn set_position(&self, pos: u64) {
        self.bar.set_position(pos);
        self.plain_update(|p| p.pos = pos);
    }

    pub fn set_message(&self, message: String) {
        if let Some(p) = &self.plain
            && let Ok(mut p) = p.lock()
        {
            p.message.clone_from(&message);
        }
        self.bar.set_message(message);
    }

    /// Ends the bar (a last plain line says how long the work took).
    pub fn finish_and_clear(&self) {
        self.bar.finish_and_clear();
        if let Some(p) = &self.plain
            && let Ok(p) = p.lock()
        {
            line(&format!(
                "{}: done, {} in {:.1} s{}",
                p.what,
                p.pos.max(p.len),
                p.start.elapsed().as_secs_f64(),
                suffix(&p.message)
            ));
        }
    }

    fn plain_update(&self, change: impl FnOnce(&mut Plain)) {
        let Some(p) = &self.plain else { return };
        let Ok(mut p) = p.lock() else { return };
        change(&mut p);
        let tenth = (p.pos * 10).checked_div(p.len).unwrap_or(0).min(10);
        let now = Instant::now();
        if tenth > p.last_tenth || now - p.last_line >= PLAIN_EVERY {
            p.last_tenth = p.last_tenth.max(tenth);
            p.last_line = now;
            let elapsed = p.start.elapsed().as_secs_f64();
            let eta = if p.pos > 0 && p.len > p.pos {
                format!(
                    ", eta {:.0} s",
                    elapsed / p.pos as f64 * (p.len - p.pos) as f64
                )
            } else {
                String::new()
            };
            line(&format!(
                "{}: {}/{} ({}%) after {elapsed:.1} s{eta}{}",
                p.what,
                p.pos,
                p.len,
                (p.pos * 100).checked_div(p.len).unwrap_or(100),
                suffix(&p.message)
            ));
        }
    }
}

fn suffix(message: &str) -> String {
    if message.is_empty() {
        String::new()
    } else {
        format!(" ({message})")
    }
}

fn line(text: &str) {
    // A closed stderr only loses progress lines.
    let _ = writeln!(std::io::stderr(), "{text}");
}
