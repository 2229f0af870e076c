use clap::Parser;

fn main() {
    let cli = surgscene::cli::Cli::parse();
    if let Err(e) = surgscene::cli::run(cli) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
