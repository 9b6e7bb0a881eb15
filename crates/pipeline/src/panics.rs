//! The binary's panic hook. Burn and cubecl report GPU failures by panicking, on the caller's
//! thread and on their own worker threads; the models crate turns the caller's panic into an
//! error (`models::guarded`). This hook keeps those panics off the terminal and keeps their
//! messages, so the error the user sees can say what the GPU stack reported.

use std::sync::Mutex;

/// The most recent messages of panics kept quiet (oldest first), at most `KEEP`.
static QUIET: Mutex<Vec<String>> = Mutex::new(Vec::new());
const KEEP: usize = 4;

/// Install the hook: a panic on main inside a guarded stage is left to its error; one on another
/// thread (the GPU runtime's own, whose failure reaches main as an error) is recorded for
/// [`with_quiet`], not printed; any other panic prints as usual.
pub fn install() {
    let default = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        let thread = std::thread::current();
        let on_main = thread.name() == Some("main");
        if on_main {
            // Inside a guarded stage the panic's message becomes the stage's error.
            if !models::in_guarded_stage() {
                default(info);
            }
            return;
        }
        let payload = info
            .payload()
            .downcast_ref::<String>()
            .map(String::as_str)
            .or_else(|| info.payload().downcast_ref::<&str>().copied())
            .unwrap_or("(no message)");
        let at = info.location().map(|l| format!(" at {}:{}", l.file(), l.line())).unwrap_or_default();
        let msg = format!("thread '{}'{at}: {}", thread.name().unwrap_or("?"), payload.lines().next().unwrap_or(""));
        let mut q = QUIET.lock().unwrap_or_else(|e| e.into_inner());
        if q.len() == KEEP {
            q.remove(0);
        }
        q.push(msg);
    }));
}

/// The quiet panics recorded since the last call, as one line (empty if none).
pub fn take_quiet() -> String {
    let mut q = QUIET.lock().unwrap_or_else(|e| e.into_inner());
    let s = q.join("; ");
    q.clear();
    s
}

/// `e` with what the GPU stack reported in quiet panics, if anything.
pub fn with_quiet(e: anyhow::Error) -> anyhow::Error {
    let q = take_quiet();
    if q.is_empty() {
        e
    } else {
        anyhow::anyhow!("{e:#} (the GPU runtime reported: {q})")
    }
}

/// A long, multi-line error (the GPU stack's chains of causes) as one line for a notice: its
/// first line and its innermost cause.
pub fn one_line(e: &anyhow::Error) -> String {
    let text = format!("{e:#}");
    let mut lines = text.lines().map(str::trim).filter(|l| !l.is_empty() && !l.starts_with('^') && !l.starts_with('│'));
    let first: String = lines.next().unwrap_or("").chars().take(300).collect();
    match lines.last() {
        Some(last) if last != first => format!("{first} ... {}", last.trim_start_matches("= ")),
        _ => first,
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_worker_threads_panic_is_kept_quiet_and_reaches_the_error() {
        super::install();
        let _ = std::thread::Builder::new().name("cubecl-like".into()).spawn(|| panic!("device lost in a worker")).unwrap().join();
        let e = super::with_quiet(anyhow::anyhow!("PointPillars forward on the GPU failed"));
        let s = format!("{e:#}");
        assert!(s.starts_with("PointPillars forward on the GPU failed (the GPU runtime reported: thread 'cubecl-like'"), "{s}");
        assert!(s.contains("device lost in a worker"), "{s}");
        // Taken once: the next error does not repeat it.
        assert_eq!(super::take_quiet(), "");
    }

    #[test]
    fn a_chain_of_causes_becomes_one_line() {
        let e = anyhow::anyhow!("WGSL compilation failed\n\nCaused by:\n  x\n   │\n   ^^^\n   = Using `u64` values requires SHADER_INT64")
            .context("PointPillars forward failed");
        let l = super::one_line(&e);
        assert!(!l.contains('\n'), "{l}");
        assert!(l.starts_with("PointPillars forward failed") && l.ends_with("Using `u64` values requires SHADER_INT64"), "{l}");
    }
}
