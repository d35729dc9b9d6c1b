//! Who this runner is, and whether another runner is still alive.

use xslider_store::{hash_bytes, registry::Lease};

pub fn this_host() -> String {
    let mut buffer = [0u8; 256];
    // SAFETY: the buffer is valid for its length; gethostname NUL-terminates within it.
    let rc = unsafe { libc::gethostname(buffer.as_mut_ptr().cast(), buffer.len()) };
    if rc != 0 {
        return "unknown-host".to_owned();
    }
    let end = buffer.iter().position(|&b| b == 0).unwrap_or(buffer.len());
    String::from_utf8_lossy(&buffer[..end]).into_owned()
}

/// True while a process with this pid exists on this host (EPERM means it exists but is not
/// ours to signal).
pub fn pid_alive(pid: u32) -> bool {
    // SAFETY: signal 0 only checks for existence and permission.
    let rc = unsafe { libc::kill(pid as libc::pid_t, 0) };
    rc == 0 || std::io::Error::last_os_error().raw_os_error() == Some(libc::EPERM)
}

/// A lease identity unique to this process and moment.
pub fn new_lease() -> Lease {
    let host = this_host();
    let pid = std::process::id();
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_nanos())
        .unwrap_or(0);
    let runner_id = hash_bytes(format!("{host}\0{pid}\0{nanos}").as_bytes())
        .short()
        .to_owned();
    Lease {
        host,
        pid,
        runner_id,
    }
}

/// The process's peak resident set size so far, in bytes (Linux reports kilobytes).
pub fn peak_rss_bytes() -> i64 {
    // SAFETY: getrusage writes into the zeroed struct we own.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    let rc = unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut usage) };
    if rc == 0 {
        usage.ru_maxrss * 1024
    } else {
        0
    }
}
