//! The binary's panic hook. Burn and cubecl report GPU failures by panicking, on the caller's
//! thread and on their own worker threads; the models crate turns the caller's panic into an
//! error (`models::guarded`). This hook keeps those panics off the terminal and keeps their
//! messages, so the error the user sees can say what the GPU stack reported.

use std::sync::Mutex;

/// The most recent messages of panics kept quiet (oldest first), at most `KEEP`.
static QUIET: Mutex<Vec<String>> = Mutex::new(Vec::new());
const KEEP: usize = 4;

/// Install the hook: a panic inside a guarded stage, or on a thread other than main (the GPU
/// runtime's own threads, whose failure reaches main as an error), is recorded, not printed;
/// any other panic prints as usual.
pub fn install() {
    let default = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        let thread = std::thread::current();
        let on_main = thread.name() == Some("main");
        if on_main && !models::in_guarded_stage() {
            return default(info);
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
