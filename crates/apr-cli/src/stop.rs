//! The graceful stop of long jobs: the first SIGINT, SIGTERM or SIGHUP asks the job to stop at
//! its next safe point, a second one exits at once (status 130).
//!
//! Only the commands that check [`requested`] install the handler ([`install`]); every other
//! command keeps the default behaviour (an interrupt ends it at once).

use std::sync::atomic::{AtomicUsize, Ordering};

static REQUESTS: AtomicUsize = AtomicUsize::new(0);

/// The exit status of a job stopped by a signal (128 + SIGINT, as shells report it).
pub const EXIT_STOPPED: i32 = 130;

/// Installs the handler; `what` names the safe point in the message the first signal prints
/// (e.g. "after this step").
pub fn install(what: &'static str) -> anyhow::Result<()> {
    ctrlc::set_handler(move || {
        if REQUESTS.fetch_add(1, Ordering::SeqCst) == 0 {
            eprintln!("\nstopping {what} (interrupt again to quit at once, losing that work)");
        } else {
            eprintln!("\ninterrupted twice: quitting now");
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
