//! `cm_set_log_callback`: the library's `log` records (targets `codemapping...`: the mapper's
//! refinement choice, coalesced windows, device rebuilds, a slow driver) handed to a C host.

use std::ffi::{c_char, c_int, c_void, CString};
use std::sync::RwLock;

use super::{guard, CmStatus, Fail};

/// The host's callback: `level` 1 error, 2 warning, 3 info, 4 debug, 5 trace; `message` valid
/// during the call only.
pub type CmLogCallback = Option<unsafe extern "C" fn(level: c_int, message: *const c_char, user_data: *mut c_void)>;

struct Sink {
    callback: unsafe extern "C" fn(c_int, *const c_char, *mut c_void),
    /// The host's pointer, handed back untouched (kept as an address so that the sink is `Sync`).
    user_data: usize,
    max_level: log::LevelFilter,
}

static SINK: RwLock<Option<Sink>> = RwLock::new(None);

/// The process's logger once a host installs a callback; it forwards to whatever [`SINK`] holds.
struct ForwardToHost;

static FORWARD: ForwardToHost = ForwardToHost;

fn accepts(sink: &Sink, metadata: &log::Metadata) -> bool {
    metadata.target().starts_with("codemapping") && metadata.level() <= sink.max_level
}

impl log::Log for ForwardToHost {
    fn enabled(&self, metadata: &log::Metadata) -> bool {
        SINK.read().is_ok_and(|s| s.as_ref().is_some_and(|s| accepts(s, metadata)))
    }

    fn log(&self, record: &log::Record) {
        let Ok(sink) = SINK.read() else { return };
        let Some(sink) = sink.as_ref().filter(|s| accepts(s, record.metadata())) else { return };
        let text = CString::new(record.args().to_string().replace('\0', " ")).expect("NUL bytes were replaced");
        // SAFETY: the host registered this function for exactly this call (header contract).
        unsafe { (sink.callback)(record.level() as c_int, text.as_ptr(), sink.user_data as *mut c_void) };
    }

    fn flush(&self) {}
}

/// See `include/codemapping.h`.
///
/// # Safety
/// `callback` must stay callable, from any thread, until it is replaced or removed.
#[no_mangle]
pub unsafe extern "C" fn cm_set_log_callback(callback: CmLogCallback, max_level: c_int, user_data: *mut c_void) -> CmStatus {
    guard(|| {
        let level = match max_level {
            1 => log::LevelFilter::Error,
            2 => log::LevelFilter::Warn,
            3 => log::LevelFilter::Info,
            4 => log::LevelFilter::Debug,
            5 => log::LevelFilter::Trace,
            other => return Err(Fail(CmStatus::ErrInvalid, format!("invalid log level: {other} (1 error, 2 warning, 3 info, 4 debug, 5 trace)"))),
        };
        let ours = || std::ptr::eq(log::logger() as *const dyn log::Log as *const (), &FORWARD as *const ForwardToHost as *const ());
        let Some(callback) = callback else {
            *SINK.write().unwrap_or_else(|e| e.into_inner()) = None;
            if ours() {
                log::set_max_level(log::LevelFilter::Off);
            }
            return Ok(());
        };
        // The first callback installs the forwarding logger; a host that already set its own
        // logger (a Rust host) keeps it, and is told so.
        if log::set_logger(&FORWARD).is_err() && !ours() {
            return Err(Fail(CmStatus::ErrInvalid, "log callback: the host process already installed another logger".into()));
        }
        *SINK.write().unwrap_or_else(|e| e.into_inner()) = Some(Sink { callback, user_data: user_data as usize, max_level: level });
        // The global level is the callback's, so that records above it (wgpu's many debug and
        // trace ones) are never built.
        log::set_max_level(level);
        Ok(())
    })
}
