//! The build's progress: a bar on a terminal, or a line every 10 % with rate and ETA in a log.

use std::time::Instant;

use indicatif::{ProgressBar, ProgressStyle};

/// A progress bar on a terminal; without one (batch logs, CI), a line every 10 % with rate and ETA.
pub(crate) struct Progress {
    bar: ProgressBar,
    plain: bool,
    len: u64,
    pos: u64,
    msg: String,
    next_pct: u64,
    start: Instant,
}

impl Progress {
    pub(crate) fn new(show: bool, len: u64, msg: &str) -> Self {
        use std::io::IsTerminal;
        let tty = std::io::stderr().is_terminal();
        let bar = if show && tty {
            let b = ProgressBar::new(len);
            b.set_style(
                ProgressStyle::with_template(
                    "{msg:>10} [{bar:40}] {pos}/{len} views, {per_sec}, eta {eta}",
                )
                .unwrap_or_else(|_| ProgressStyle::default_bar())
                .progress_chars("=> "),
            );
            b.set_message(msg.to_string());
            b
        } else {
            ProgressBar::hidden()
        };
        Self {
            bar,
            plain: show && !tty,
            len,
            pos: 0,
            msg: msg.to_string(),
            next_pct: 10,
            start: Instant::now(),
        }
    }

    pub(crate) fn inc(&mut self, n: u64) {
        self.bar.inc(n);
        self.pos += n;
        if self.plain && self.len > 0 {
            let pct = self.pos * 100 / self.len;
            if pct >= self.next_pct {
                let dt = self.start.elapsed().as_secs_f64();
                let rate = self.pos as f64 / dt.max(1e-9);
                eprintln!(
                    "{}: {}/{} views ({pct} %), {rate:.1} views/s, eta {:.0} s",
                    self.msg,
                    self.pos,
                    self.len,
                    (self.len - self.pos) as f64 / rate.max(1e-9)
                );
                self.next_pct = (pct / 10 + 1) * 10;
            }
        }
    }

    pub(crate) fn finish(&self) {
        self.bar.finish_and_clear();
    }
}
