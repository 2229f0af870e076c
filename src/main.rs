fn main() {
    let cli = surgscene::cli::parse_or_exit(std::env::args_os().collect());
    if let Err(e) = surgscene::cli::run(cli) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
