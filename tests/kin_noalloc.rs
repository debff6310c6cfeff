//! The control loop's kinematics calls allocate nothing after setup: forward kinematics, the
//! equilibrium, the Jacobian, a warm inverse kinematics solve, and a cold solve on a built table;
//! the continuation walks, the path-checked solves and the branch search.
//! Only allocations on the test's own thread count (the harness's threads may allocate while it
//! runs, e.g. on a loaded machine).

mod alloc_support;

use alloc_support::{assert_the_counter_counts, counted};
use cannula::config::Config;
use cannula::kinematics::{IkCache, IkOptions, IkTarget, Joints, Model, PathOptions};

#[test]
fn the_counter_counts() {
    assert_the_counter_counts();
}

#[test]
fn hot_path_does_not_allocate() {
    let (c, _) = Config::load(concat!(env!("CARGO_MANIFEST_DIR"), "/config/default.toml")).unwrap();
    let m = Model::from_config(&c).unwrap();
    let table = m.seed_table(256);
    let mut q = Joints::new(&[-150.0, -110.0, -70.0], &[0.3, 1.9, -0.7]).unwrap();
    let mut sol = m.forward(&q, None).unwrap();
    let opts = IkOptions::default();
    let loop_opts = IkOptions::control_loop();
    let path = PathOptions::default();
    let home = Joints::new(&[-205.0, -150.0, -125.0], &[0.0, 0.6, -0.5]).unwrap();
    let home_sol = m.forward(&home, None).unwrap();
    let mut reached_on_path = 0;
    let mut cache = IkCache::default();

    let mut reached = 0;
    let ((), counts) = counted(|| {
        for k in 0..200 {
            q.alpha_rad[1] += 0.002;
            q.beta_mm[2] -= 0.01;
            sol = m.forward(&q, Some(sol.theta())).unwrap();
            let eq = m.equilibrium(&q, Some(sol.theta())).unwrap();
            let jac = m.jacobian(&q, &sol).unwrap();
            std::hint::black_box((&eq, &jac));
            let mut target = IkTarget::from_solution(&sol, k % 2 == 0, false);
            target.position_mm.y += 0.1;
            let r = m.inverse(&target, &q, Some(sol.theta()), &opts).unwrap();
            reached += r.reachable as usize;
            let mut clamped = r.joints;
            m.clamp_to_feasible(&mut clamped);
            m.check_joints(&clamped).unwrap();
            // The loop's continuation-checked solve, and the pre-motion walks and searches.
            let w = m
                .inverse_warm_on_path(&target, &q, sol.theta(), &loop_opts, &path)
                .unwrap();
            reached_on_path += w.reachable as usize;
            // The same with the loop's cache carried from solve to solve (as move_tip does).
            let wc = m
                .inverse_warm_on_path_cached(
                    &target,
                    &q,
                    sol.theta(),
                    &loop_opts,
                    &path,
                    &mut cache,
                )
                .unwrap();
            reached_on_path += wc.reachable as usize;
            if k % 50 == 0 {
                let c = m.inverse_cold(&target, &table, &opts).unwrap();
                let walked = m
                    .follow_path(&home, home_sol.theta(), &q, &path, true)
                    .unwrap();
                let p = m
                    .inverse_on_path(&target, &home, home_sol.theta(), Some(&table), &opts, &path)
                    .unwrap();
                let b = m.other_branches(&q, sol.theta()).unwrap();
                std::hint::black_box((&c, &walked, &p, &b));
            }
        }
    });
    assert_eq!(counts.allocations, 0, "allocations on the hot path");
    assert!(reached > 150, "warm IK reached only {reached} of 200");
    assert!(
        reached_on_path > 300,
        "{reached_on_path} of 400 on the path (200 without the cache, 200 with)"
    );
}
