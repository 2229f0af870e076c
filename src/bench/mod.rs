//! Benchmarks (issue #8): figures, not timed tests. `model` times every stage of one frame,
//! `server` drives real WebSocket streams against the server; `peak` measures the machine's
//! limits in the same run; `precision` counts the answers bf16 changes against f32; `stats` is
//! the one place percentiles are computed.
//! `bench/compare.sh` runs the same workloads in PyTorch, ONNX Runtime and OpenVINO.

pub mod cpu_time;
pub mod flops;
pub mod input;
pub mod model;
pub mod peak;
pub mod precision;
pub mod rss;
pub mod server;
pub mod stats;

/// The CPU's model name (`/proc/cpuinfo`), or `unknown CPU`.
pub fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| t.lines().find(|l| l.starts_with("model name")).and_then(|l| l.split_once(':')).map(|(_, v)| v.trim().to_string()))
        .unwrap_or_else(|| "unknown CPU".into())
}

#[cfg(test)]
pub(crate) mod tests {
    /// Every variant's `name` (what the text reports print) is its `--flag` value and its JSON
    /// value, so a report can be pasted back as a command line.
    pub(crate) fn names_are_the_flag_values_and_the_json_ones<T: clap::ValueEnum + serde::Serialize>(name: impl Fn(&T) -> &'static str) {
        for v in T::value_variants() {
            assert_eq!(v.to_possible_value().expect("no skipped variants").get_name(), name(v));
            assert_eq!(serde_json::to_value(v).expect("serialises"), name(v));
        }
    }
}
