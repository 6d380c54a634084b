//! Ctrl-C, SIGTERM and SIGHUP. The handler is installed only by the commands that
//! need it (watch mode, and runs with the Slurm executor, which must cancel what they
//! submitted); elsewhere the signals end the process as usual. The first signal sets a
//! flag those commands poll; a second one ends the process at once.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, OnceLock};

use anyhow::{Context, Result};

static FLAG: OnceLock<Arc<AtomicBool>> = OnceLock::new();

/// The flag set by the first interrupt, installing the handler on first use.
pub fn flag() -> Result<Arc<AtomicBool>> {
    if let Some(f) = FLAG.get() {
        return Ok(Arc::clone(f));
    }
    let f = Arc::new(AtomicBool::new(false));
    let g = Arc::clone(&f);
    ctrlc::set_handler(move || {
        if g.swap(true, Ordering::SeqCst) {
            eprintln!("faceflow: interrupted again: exiting now (Slurm jobs not yet cancelled keep running)");
            std::process::exit(130);
        }
    })
    .context("installing the Ctrl-C handler")?;
    let _ = FLAG.set(Arc::clone(&f));
    Ok(f)
}
