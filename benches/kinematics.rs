//! Criterion benches of the control loop's kinematics on the three-tube bench model:
//! forward kinematics (equilibrium + tip pose), the Jacobian, warm IK (target 0.1 mm away, with
//! and without the null-space objectives; the loop's 0.01 mm solve, with the Jacobian it carries
//! from cycle to cycle and without) and cold IK (from the home
//! configuration, and from the seed table).

use std::hint::black_box;

use cannula::config::Config;
use cannula::kinematics::{IkCache, IkOptions, IkTarget, Joints, Model, PathOptions};
use criterion::{criterion_group, criterion_main, Criterion};

fn model() -> Model {
    let (c, _) = Config::load(concat!(env!("CARGO_MANIFEST_DIR"), "/config/default.toml")).unwrap();
    Model::from_config(&c).unwrap()
}

fn bench(c: &mut Criterion) {
    let m = model();
    let q = Joints::new(&[-150.0, -110.0, -70.0], &[0.3, 1.9, -0.7]).unwrap();
    let sol = m.forward(&q, None).unwrap();
    let opts = IkOptions::default();

    c.bench_function("fk_warm", |b| {
        b.iter(|| m.forward(black_box(&q), Some(sol.theta())).unwrap())
    });
    c.bench_function("fk_cold", |b| {
        b.iter(|| m.forward(black_box(&q), None).unwrap())
    });
    c.bench_function("jacobian", |b| {
        b.iter(|| m.jacobian(black_box(&q), &sol).unwrap())
    });

    let mut near = IkTarget::from_solution(&sol, false, false);
    near.position_mm.x += 0.1;
    c.bench_function("ik_warm_position_0.1mm", |b| {
        b.iter(|| {
            m.inverse(black_box(&near), &q, Some(sol.theta()), &opts)
                .unwrap()
        })
    });
    let mut near_dir = IkTarget::from_solution(&sol, true, false);
    near_dir.position_mm.x += 0.1;
    c.bench_function("ik_warm_position_direction_0.1mm", |b| {
        b.iter(|| {
            m.inverse(black_box(&near_dir), &q, Some(sol.theta()), &opts)
                .unwrap()
        })
    });

    let far = IkTarget::new([0.0, 0.0, 1000.0], None, None).unwrap();
    let loop_opts = IkOptions::control_loop();
    c.bench_function("ik_warm_unreachable_control_loop_cap", |b| {
        b.iter(|| {
            m.inverse(black_box(&far), &q, Some(sol.theta()), &loop_opts)
                .unwrap()
        })
    });

    let target = IkTarget::from_solution(&sol, false, false);
    let home = m.home();
    c.bench_function("ik_cold_from_home", |b| {
        b.iter(|| m.inverse(black_box(&target), &home, None, &opts).unwrap())
    });
    let seeds = m.seed_table(4096);
    c.bench_function("ik_cold_seeded", |b| {
        b.iter(|| m.inverse_cold(black_box(&target), &seeds, &opts).unwrap())
    });

    // The loop's warm IK alone (metric, one null-space step on the cheap objectives).
    c.bench_function("ik_warm_control_loop_0.01mm", |b| {
        let mut step = IkTarget::from_solution(&sol, false, false);
        step.position_mm.x += 0.01;
        b.iter(|| {
            m.inverse(black_box(&step), &q, Some(sol.theta()), &loop_opts)
                .unwrap()
        })
    });
    // The off-loop warm solve without secondary objectives: the metric's minimum-norm answer.
    let bare = IkOptions {
        null_space_iterations: 0,
        ..IkOptions::default()
    };
    c.bench_function("ik_warm_position_0.1mm_no_objectives", |b| {
        b.iter(|| {
            m.inverse(black_box(&near), &q, Some(sol.theta()), &bare)
                .unwrap()
        })
    });
    // The loop's solve: warm IK plus the continuation step from the commanded joints, with the
    // IK cache as the loop carries it: 50 cycles of 0.01 mm along x from `q` first (the cached
    // Jacobian is then whatever those cycles left: taken up to 0.5 mm of joint motion back),
    // then the next cycle's solve, each iteration from a copy of that cache.
    let path = PathOptions::default();
    let mut cache = IkCache::default();
    let (mut q_run, mut theta_run) = (q, sol.equilibrium.theta_rad);
    let mut tip_run = IkTarget::from_solution(&sol, false, false);
    for _ in 0..50 {
        tip_run.position_mm.x += 0.01;
        let r = m
            .inverse_warm_on_path_cached(
                &tip_run,
                &q_run,
                &theta_run[..3],
                &loop_opts,
                &path,
                &mut cache,
            )
            .unwrap();
        assert!(r.reachable);
        (q_run, theta_run) = (r.joints, r.solution.equilibrium.theta_rad);
    }
    tip_run.position_mm.x += 0.01;
    c.bench_function("ik_warm_on_path_control_loop_0.01mm", |b| {
        b.iter(|| {
            let mut c = cache;
            m.inverse_warm_on_path_cached(
                black_box(&tip_run),
                &q_run,
                &theta_run[..3],
                &loop_opts,
                &path,
                &mut c,
            )
            .unwrap()
        })
    });
    // The same cycle without a cached Jacobian (the loop's first cycle, or one whose cache no
    // longer serves), from `q`.
    c.bench_function("ik_warm_on_path_control_loop_0.01mm_fresh_jacobian", |b| {
        let mut step = IkTarget::from_solution(&sol, false, false);
        step.position_mm.x += 0.01;
        b.iter(|| {
            m.inverse_warm_on_path(black_box(&step), &q, sol.theta(), &loop_opts, &path)
                .unwrap()
        })
    });
    // A cold answer that must hold along the line from the configured home pose: targets the
    // robot reaches from home (so a path-consistent answer exists), cycled.
    let (config, _) =
        Config::load(concat!(env!("CARGO_MANIFEST_DIR"), "/config/default.toml")).unwrap();
    let home = cannula::control::daemon::home_joints(&m, &config.control).unwrap();
    let home_sol = m.forward(&home, None).unwrap();
    let targets: Vec<IkTarget> = (0..16)
        .filter_map(|k| {
            let u = [0.2 + 0.04 * k as f64, 0.5, 0.3 + 0.03 * k as f64];
            let a = [0.3 * k as f64 - 2.0, 1.5 - 0.2 * k as f64, 0.1 * k as f64];
            let q = m.joints_from_unit(&u, &a);
            let walk = m
                .follow_path(&home, home_sol.theta(), &q, &path, false)
                .ok()?;
            walk.holds()
                .then(|| IkTarget::from_solution(&walk.solution, false, false))
        })
        .collect();
    assert!(targets.len() >= 8, "{} targets", targets.len());
    let mut k = 0;
    c.bench_function("ik_cold_with_path_check_from_home", |b| {
        b.iter(|| {
            k = (k + 1) % targets.len();
            let r = m
                .inverse_on_path(
                    black_box(&targets[k]),
                    &home,
                    home_sol.theta(),
                    Some(&seeds),
                    &opts,
                    &path,
                )
                .unwrap();
            assert!(r.result.reachable);
            r
        })
    });
}

criterion_group! {
    name = benches;
    config = Criterion::default()
        .sample_size(50)
        .warm_up_time(std::time::Duration::from_millis(500))
        .measurement_time(std::time::Duration::from_secs(2));
    targets = bench
}
criterion_main!(benches);
