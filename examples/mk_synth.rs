// Temporary helper until `surgscene synth` is merged.
use surgscene::data::synth::{write_dataset, Domain, SynthConfig};
fn main() {
    let a: Vec<String> = std::env::args().collect();
    let domain = if a[2] == "target" { Domain::Target } else { Domain::Source };
    let mut cfg = SynthConfig::new(domain, 7);
    cfg.width = a[3].parse().unwrap();
    cfg.height = a[4].parse().unwrap();
    let seqs: Vec<u32> = a[5].split(',').map(|s| s.parse().unwrap()).collect();
    let n: usize = a[6].parse().unwrap();
    let s = write_dataset(&cfg, std::path::Path::new(&a[1]), &seqs, n).unwrap();
    eprintln!("{s:?}");
}
