//! Writes synthetic calibration measurements of the bench design with the perturbation
//! (curvatures 5 % off, stage zeros 1 mm and 2 degrees off, an unknown tracker pose, 0.2 mm
//! noise) to stdout, the true parameters in its header comments. The file in tests/data/ is
//! this program's output:
//!
//! `cargo run --release --example calibration_data > tests/data/calibration_bench.csv`
//!
//! Arguments (all optional): `--config FILE --rows N --sequence N --noise-mm X --seed N`.

use cannula::calibration::synthetic::{bench_truth, generate, SyntheticOptions};
use cannula::config::Config;

fn main() -> anyhow::Result<()> {
    let mut config_path = "config/default.toml".to_string();
    let mut options = SyntheticOptions::default();
    let mut args = std::env::args().skip(1);
    while let Some(flag) = args.next() {
        let value = args
            .next()
            .ok_or_else(|| anyhow::anyhow!("{flag} needs a value"))?;
        match flag.as_str() {
            "--config" => config_path = value,
            "--rows" => options.rows = value.parse()?,
            "--sequence" => options.sequence = value.parse()?,
            "--noise-mm" => options.noise_mm = value.parse()?,
            "--seed" => options.seed = value.parse()?,
            other => anyhow::bail!("unknown argument {other}"),
        }
    }
    let (config, _) = Config::load(&config_path)?;
    let truth = bench_truth(&config.tubes);
    print!(
        "{}",
        generate(&config, &truth, options).map_err(anyhow::Error::msg)?
    );
    Ok(())
}
