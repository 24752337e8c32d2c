//! The progress display of `hairgi bake` on a terminal (`--progress`, the
//! default when stderr is a terminal).
//!
//! One status line, redrawn in place: the frame, the running stage, items
//! done of the total, the rate, the time left and the time the stage has run.
//! The core reports `begin` / `end` round every stage and `update` counts
//! where a stage counts its work (the GI); the bridge reports the stages the
//! Python side runs (read, write, preview, verify). A ticker thread redraws the
//! line twice a second, so a stage that counts nothing still shows that it is
//! running and for how long. A finished stage leaves one line that stays:
//! `hairgi  frame 1 (1/4)  filter      824,537 -> 229,235  in 3.41 s  (241,800/s)`.

use std::io::Write;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use hairgi::types::Progress;

/// Redraws of the status line from `update`: at most one per this.
const MIN_REDRAW: Duration = Duration::from_millis(100);
/// The ticker's period.
const TICK: Duration = Duration::from_millis(500);

struct Active {
    stage: String,
    total: usize,
    start: Instant,
}

#[derive(Default)]
struct State {
    frame: String,
    active: Option<Active>,
    /// Characters of the status line now on screen (blanked before the next).
    shown: usize,
    last_draw: Option<Instant>,
    stop: bool,
}

struct Shared {
    state: Mutex<State>,
    /// Items done in the active stage (`update` from worker threads: the largest seen).
    done: AtomicUsize,
    wake: Condvar,
}

/// The display; `Drop` stops its ticker thread.
pub struct Display {
    shared: Arc<Shared>,
    ticker: Option<JoinHandle<()>>,
    enabled: AtomicBool,
}

impl Display {
    pub fn new() -> Self {
        let shared = Arc::new(Shared { state: Mutex::new(State::default()), done: AtomicUsize::new(0), wake: Condvar::new() });
        let s = Arc::clone(&shared);
        let ticker = std::thread::Builder::new()
            .name("hairgi-progress".into())
            .spawn(move || {
                let mut st = s.state.lock().unwrap_or_else(|e| e.into_inner());
                while !st.stop {
                    st = s.wake.wait_timeout(st, TICK).unwrap_or_else(|e| e.into_inner()).0;
                    if !st.stop && st.active.is_some() {
                        let done = s.done.load(Ordering::Relaxed);
                        draw(&mut st, done);
                    }
                }
            })
            .ok();
        Display { shared, ticker, enabled: AtomicBool::new(true) }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, State> {
        self.shared.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// What the lines say in front of the stage: `frame 1 (1/4)`, `plan`.
    pub fn set_frame(&self, frame: &str) {
        self.lock().frame = frame.to_string();
    }

    /// Ends the display: the status line is blanked, nothing is drawn after.
    pub fn close(&self) {
        self.enabled.store(false, Ordering::Relaxed);
        let mut st = self.lock();
        st.active = None;
        blank(&mut st);
    }
}

impl Drop for Display {
    fn drop(&mut self) {
        self.lock().stop = true;
        self.shared.wake.notify_all();
        if let Some(t) = self.ticker.take() {
            let _ = t.join();
        }
    }
}

impl Progress for Display {
    fn update(&self, stage: &str, done: usize, total: usize) {
        if !self.enabled.load(Ordering::Relaxed) {
            return;
        }
        self.shared.done.fetch_max(done, Ordering::Relaxed);
        // Worker threads: never wait for the display.
        let Ok(mut st) = self.shared.state.try_lock() else { return };
        match &mut st.active {
            Some(a) if a.stage == stage => a.total = total,
            _ => {
                // A stage that did not say `begin`.
                st.active = Some(Active { stage: stage.to_string(), total, start: Instant::now() });
            }
        }
        if st.last_draw.is_some_and(|t| t.elapsed() < MIN_REDRAW) && done < total {
            return;
        }
        let done = self.shared.done.load(Ordering::Relaxed);
        draw(&mut st, done);
    }

    fn begin(&self, stage: &str, total: usize) {
        if !self.enabled.load(Ordering::Relaxed) {
            return;
        }
        let mut st = self.lock();
        self.shared.done.store(0, Ordering::Relaxed);
        st.active = Some(Active { stage: stage.to_string(), total, start: Instant::now() });
        draw(&mut st, 0);
    }

    fn end(&self, stage: &str, n_in: usize, n_out: usize, seconds: f64) {
        if !self.enabled.load(Ordering::Relaxed) {
            return;
        }
        let mut st = self.lock();
        if st.active.as_ref().is_some_and(|a| a.stage == stage) {
            st.active = None;
        }
        blank(&mut st);
        let line = finished_line(&st.frame, stage, n_in, n_out, seconds);
        let mut err = std::io::stderr().lock();
        let _ = writeln!(err, "{line}");
        let _ = err.flush();
        st.last_draw = Some(Instant::now());
    }
}

fn blank(st: &mut State) {
    if st.shown > 0 {
        let mut err = std::io::stderr().lock();
        let _ = write!(err, "\r{}\r", " ".repeat(st.shown));
        let _ = err.flush();
        st.shown = 0;
    }
}

fn draw(st: &mut State, done: usize) {
    let Some(a) = &st.active else { return };
    let line = status_line(&st.frame, &a.stage, done, a.total, a.start.elapsed().as_secs_f64());
    let n = line.chars().count();
    let pad = st.shown.saturating_sub(n);
    let mut err = std::io::stderr().lock();
    let _ = write!(err, "\r{line}{}", " ".repeat(pad));
    let _ = err.flush();
    st.shown = n;
    st.last_draw = Some(Instant::now());
}

/// `hairgi  frame 1 (1/4)  gi          412,000/824,537  50%  103,000/s  ETA 4 s  elapsed 4.0 s`;
/// without counts (a stage that reports only its start): the total and the elapsed time.
pub fn status_line(frame: &str, stage: &str, done: usize, total: usize, elapsed: f64) -> String {
    let mut s = format!("hairgi  {frame}  {stage:<11} ");
    if done > 0 && total > 0 {
        let rate = done as f64 / elapsed.max(1e-9);
        let left = total.saturating_sub(done) as f64 / rate.max(1e-9);
        s += &format!(
            "{}/{}  {:>3.0}%  {}/s  ETA {}  elapsed {}",
            thousands(done),
            thousands(total),
            100.0 * done as f64 / total as f64,
            thousands(rate.round() as usize),
            duration(left),
            duration(elapsed)
        );
    } else if total > 0 {
        s += &format!("{} in  elapsed {}", thousands(total), duration(elapsed));
    } else {
        s += &format!("elapsed {}", duration(elapsed));
    }
    s
}

/// `hairgi  frame 1 (1/4)  filter      824,537 -> 229,235  in 3.41 s  (241,800/s)`.
pub fn finished_line(frame: &str, stage: &str, n_in: usize, n_out: usize, seconds: f64) -> String {
    let mut s = format!("hairgi  {frame}  {stage:<11} ");
    if n_in > 0 || n_out > 0 {
        s += &format!("{} -> {}  ", thousands(n_in), thousands(n_out));
    }
    s += &format!("in {seconds:.2} s");
    if n_in > 0 && seconds > 0.0 {
        s += &format!("  ({}/s)", thousands((n_in as f64 / seconds).round() as usize));
    }
    s
}

fn thousands(n: usize) -> String {
    let digits = n.to_string();
    let mut out = String::with_capacity(digits.len() + digits.len() / 3);
    for (i, c) in digits.chars().enumerate() {
        if i > 0 && (digits.len() - i).is_multiple_of(3) {
            out.push(',');
        }
        out.push(c);
    }
    out
}

fn duration(seconds: f64) -> String {
    if !seconds.is_finite() {
        return "?".into();
    }
    if seconds < 60.0 {
        format!("{seconds:.1} s")
    } else {
        let s = seconds.round() as u64;
        format!("{}:{:02} min", s / 60, s % 60)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lines() {
        assert_eq!(thousands(0), "0");
        assert_eq!(thousands(999), "999");
        assert_eq!(thousands(1000), "1,000");
        assert_eq!(thousands(12_000_000), "12,000,000");
        assert_eq!(duration(4.04), "4.0 s");
        assert_eq!(duration(61.0), "1:01 min");
        assert_eq!(
            status_line("frame 1 (1/4)", "gi", 500, 1000, 2.0),
            "hairgi  frame 1 (1/4)  gi          500/1,000   50%  250/s  ETA 2.0 s  elapsed 2.0 s"
        );
        assert_eq!(status_line("plan", "read", 0, 0, 1.25), "hairgi  plan  read        elapsed 1.2 s");
        assert_eq!(
            finished_line("frame 1 (1/4)", "filter", 824_537, 229_235, 2.0),
            "hairgi  frame 1 (1/4)  filter      824,537 -> 229,235  in 2.00 s  (412,269/s)"
        );
        assert_eq!(finished_line("after the bake", "save", 0, 0, 0.5), "hairgi  after the bake  save        in 0.50 s");
    }
}
