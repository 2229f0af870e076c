//! `surgscene serve` settings: defaults < TOML file < environment < flags, and start-up failures.

use clap::Parser;
use surgscene::cli::{Cli, Command};

fn config(args: &[&str]) -> anyhow::Result<surgscene::server::ServerConfig> {
    let cli = Cli::try_parse_from(std::iter::once("surgscene").chain(std::iter::once("serve")).chain(args.iter().copied()))?;
    #[allow(irrefutable_let_patterns)] // more subcommands arrive with the merge
    let Command::Serve(a) = cli.command
    else {
        panic!("not serve")
    };
    a.to_config()
}

#[test]
fn file_env_and_flags_layer_in_that_order() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("serve.toml");
    std::fs::write(&path, "addr = \"127.0.0.1:9000\"\nmax_batch = 5\nqueue_capacity = 7\n[limits]\nmax_boxes = 12\n").unwrap();
    let p = path.to_str().unwrap();

    let c = config(&["--config", p]).unwrap();
    assert_eq!((c.addr.port(), c.max_batch, c.queue_capacity, c.limits.max_boxes), (9000, 5, 7, 12));
    assert_eq!(c.limits.max_image_width, 4096, "unset keys keep their defaults");

    // SAFETY-free in edition 2021; no other test in this binary reads this variable.
    std::env::set_var("SURGSCENE_QUEUE_CAPACITY", "9");
    let c = config(&["--config", p, "--max-batch", "2", "--max-boxes", "3"]).unwrap();
    std::env::remove_var("SURGSCENE_QUEUE_CAPACITY");
    assert_eq!((c.max_batch, c.queue_capacity, c.limits.max_boxes), (2, 9, 3));

    std::fs::write(&path, "max_bach = 5\n").unwrap();
    let err = config(&["--config", p]).unwrap_err().to_string();
    assert!(err.contains("max_bach") && err.contains("serve.toml"), "{err}");
}

/// `--spin-ms` (busy-waiting workers between frames) is off unless asked for, from the file or
/// the flag, and reaches the engine.
#[test]
fn spinning_is_off_by_default_and_set_like_the_other_engine_settings() {
    let c = config(&[]).unwrap();
    assert_eq!((c.spin_ms, c.engine().spin), (0, std::time::Duration::ZERO));
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("serve.toml");
    std::fs::write(&path, "spin_ms = 80\n").unwrap();
    let p = path.to_str().unwrap();
    assert_eq!(config(&["--config", p]).unwrap().engine().spin, std::time::Duration::from_millis(80));
    assert_eq!(config(&["--config", p, "--spin-ms", "100"]).unwrap().spin_ms, 100);
    assert!(config(&["--spin-ms", "-1"]).is_err(), "a negative window is refused");
}

#[test]
fn defaults_are_loopback_and_safe() {
    let c = config(&[]).unwrap();
    assert!(c.addr.ip().is_loopback());
    assert_eq!(c.addr.port(), 8080);
    assert!(c.api_keys.is_empty() && !c.insecure_no_auth);
}

#[test]
fn a_missing_weights_folder_fails_at_start_up_naming_it() {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_surgscene"))
        .args(["serve", "--weights", "/nonexistent/weights-dir", "--addr", "127.0.0.1:0"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("/nonexistent/weights-dir"), "{err}");
}

/// `--device` is checked before the server listens: an unknown name lists the choices, and
/// CUDA in a CPU-only build says how to build it.
#[test]
fn serve_refuses_a_device_it_cannot_use_at_start_up() {
    let serve = |device: &str| {
        std::process::Command::new(env!("CARGO_BIN_EXE_surgscene"))
            .args(["serve", "--device", device, "--addr", "127.0.0.1:0", "--warmup-frames", "0"])
            .current_dir(env!("CARGO_MANIFEST_DIR"))
            .output()
            .unwrap()
    };
    let out = serve("tpu");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("cpu, cuda or cuda:N"), "{err}");
    if !cfg!(feature = "cuda") {
        let out = serve("cuda:0");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains("--features cuda"), "{err}");
    }
}
