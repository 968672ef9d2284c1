//! The graceful stop of long jobs: the first SIGINT, SIGTERM or SIGHUP asks the job to stop at
//! its next safe point, a second one exits at once (status 130).
//!
//! Only the commands that check [`requested`] install the handler ([`install`]); every other
//! command keeps the default behaviour (an interrupt ends it at once).

use std::sync::atomic::{AtomicU32, AtomicUsize, Ordering};

static REQUESTS: AtomicUsize = AtomicUsize::new(0);

/// The process the job waits on (0: none): `apr sweep`'s training or evaluation, started in
/// a process group of its own so that a terminal's Ctrl-C reaches it only through here.
static CHILD: AtomicU32 = AtomicU32::new(0);

/// Sends `signal` (e.g. `TERM`) to the child process, if any.
fn signal_child(signal: &str) {
    let pid = CHILD.load(Ordering::SeqCst);
    if pid != 0 {
        let _ = std::process::Command::new("kill")
            .arg(format!("-{signal}"))
            .arg(pid.to_string())
            .status();
    }
}

/// Names the child process that a stop is passed on to (`None` when it ended): the first
/// signal reaches it as one SIGTERM (it stops at its own safe point), the second as SIGKILL.
pub fn set_child(pid: Option<u32>) {
    CHILD.store(pid.unwrap_or(0), Ordering::SeqCst);
}

/// The exit status of a job stopped by a signal (128 + SIGINT, as shells report it).
pub const EXIT_STOPPED: i32 = 130;

/// Installs the handler; `what` names the safe point in the message the first signal prints
/// (e.g. "after this step").
pub fn install(what: &'static str) -> anyhow::Result<()> {
    ctrlc::set_handler(move || {
        if REQUESTS.fetch_add(1, Ordering::SeqCst) == 0 {
            eprintln!("\nstopping {what} (interrupt again to quit at once, losing that work)");
            signal_child("TERM");
        } else {
            eprintln!("\ninterrupted twice: quitting now");
            signal_child("KILL");
            std::process::exit(EXIT_STOPPED);
        }
    })
    .map_err(|e| anyhow::anyhow!("installing the interrupt handler: {e}"))
}

/// Whether a stop was asked for.
pub fn requested() -> bool {
    REQUESTS.load(Ordering::SeqCst) > 0
}

/// The error a stopped job returns: `main` prints it and exits with [`EXIT_STOPPED`].
#[derive(Debug)]
pub struct Stopped(pub String);

impl std::fmt::Display for Stopped {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for Stopped {}
