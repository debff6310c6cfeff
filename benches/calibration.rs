//! Criterion bench of `cannula calibrate`'s work on the 200-row synthetic bench measurements
//! (tests/data/calibration_bench.csv): the fit alone, and the fit with the 5-fold
//! cross-validation (what the command runs by default). Goal: under 2 s.

use std::hint::black_box;
use std::time::Duration;

use cannula::calibration::{
    calibrate, measurements, parse_fit_list, CalibrationOptions, DEFAULT_FIT,
};
use cannula::config::Config;
use cannula::kinematics::Model;
use criterion::{criterion_group, criterion_main, Criterion};

fn bench(c: &mut Criterion) {
    let dir = env!("CARGO_MANIFEST_DIR");
    let (config, _) = Config::load(format!("{dir}/config/default.toml")).unwrap();
    let model = Model::from_config(&config).unwrap();
    let text = std::fs::read_to_string(format!("{dir}/tests/data/calibration_bench.csv")).unwrap();
    let data = measurements::parse(&text, &model).unwrap();
    assert_eq!(data.rows.len(), 200);
    let names: Vec<String> = (0..3).map(|i| model.tube_name(i).to_owned()).collect();
    let fit = parse_fit_list(DEFAULT_FIT, &names, true).unwrap();
    let mut group = c.benchmark_group("calibration_200_rows");
    group
        .sample_size(10)
        .measurement_time(Duration::from_secs(20));
    for folds in [0, 5] {
        let options = CalibrationOptions {
            fit: fit.clone(),
            folds,
            ..CalibrationOptions::default()
        };
        let name = if folds == 0 {
            "fit"
        } else {
            "fit_and_5_fold_cv"
        };
        group.bench_function(name, |b| {
            b.iter(|| calibrate(&config, black_box(&data), &options).unwrap())
        });
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
