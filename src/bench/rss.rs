//! Resident memory of this process from `/proc/self/status` (Linux): `VmRSS` now and `VmHWM`,
//! the peak since start. Elsewhere the figures are `None`, never guessed.

use serde::Serialize;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Rss {
    /// Resident set size now, bytes.
    pub current_bytes: u64,
    /// Peak resident set size since the process started, bytes.
    pub peak_bytes: u64,
}

/// Read this process's RSS; `None` where `/proc/self/status` is absent or unreadable.
pub fn read() -> Option<Rss> {
    let text = std::fs::read_to_string("/proc/self/status").ok()?;
    parse_status(&text)
}

/// Parse the `VmRSS:` and `VmHWM:` lines (values in kB) of a `/proc/<pid>/status` text.
pub fn parse_status(text: &str) -> Option<Rss> {
    let field = |name: &str| -> Option<u64> {
        let line = text.lines().find(|l| l.starts_with(name))?;
        let kb: u64 = line[name.len()..].trim().trim_end_matches("kB").trim().parse().ok()?;
        Some(kb * 1024)
    };
    Some(Rss { current_bytes: field("VmRSS:")?, peak_bytes: field("VmHWM:")? })
}

/// Bytes as MiB, for tables.
pub fn mib(bytes: u64) -> f64 {
    bytes as f64 / (1024.0 * 1024.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_the_proc_status_format() {
        let text = "Name:\tsurgscene\nVmPeak:\t  999 kB\nVmHWM:\t  204800 kB\nVmRSS:\t  102400 kB\nThreads:\t3\n";
        let r = parse_status(text).unwrap();
        assert_eq!(r, Rss { current_bytes: 100 * 1024 * 1024, peak_bytes: 200 * 1024 * 1024 });
        assert_eq!(mib(r.peak_bytes), 200.0);
        assert!(parse_status("Name:\tx\nVmRSS:\t12 kB\n").is_none(), "no VmHWM line");
        assert!(parse_status("VmRSS:\tlots kB\nVmHWM:\t1 kB\n").is_none(), "not a number");
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn this_process_has_a_resident_set_no_larger_than_its_peak() {
        let r = read().expect("/proc/self/status on Linux");
        assert!(r.current_bytes > 0 && r.current_bytes <= r.peak_bytes, "{r:?}");
    }
}
