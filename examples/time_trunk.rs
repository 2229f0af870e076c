// Temporary timing probe: trunk forward / forward+backward at a given size.
use candle_core::{Device, Tensor};
use surgscene::model::config::{ModelConfig, Variant};
fn main() {
    let a: Vec<String> = std::env::args().collect();
    let bw: usize = a[1].parse().unwrap();
    let (w, h): (usize, usize) = (a[2].parse().unwrap(), a[3].parse().unwrap());
    let mut cfg = ModelConfig::paper(Variant::Frame, surgscene::labels::PAPER_VOCAB.iter().map(|s| s.to_string()).collect());
    cfg.extractor.base_width = bw;
    let (model, _vm) = surgscene::model::init::init_model(cfg, 0, None, &Device::Cpu).unwrap();
    let x = Tensor::rand(0f32, 1f32, (1, 3, h, w), &Device::Cpu).unwrap();
    let boxes = [[0i64, 0, w as i64 - 1, h as i64 - 1], [10, 10, 100, 100]];
    for _ in 0..3 {
        let t = std::time::Instant::now();
        let f = model.extractor.features(&x, &boxes, (w as u32, h as u32), false).unwrap();
        let t1 = t.elapsed();
        let t = std::time::Instant::now();
        let f2 = model.extractor.features(&x, &boxes, (w as u32, h as u32), true).unwrap();
        let t2 = t.elapsed();
        let g = f2.sum_all().unwrap().backward().unwrap();
        let t3 = t.elapsed();
        drop((f, g));
        eprintln!("eval fwd {:?}  train fwd {:?}  train fwd+bwd {:?}", t1, t2, t3);
    }
}
