//! Criterion benchmarks of the control core: DARE (4x4 robot, 30x30 random), `act` with
//! k = 10, one robot episode (T = 240, k = 10), and the battery QP (one solve, h = 24; the
//! two-stage scenario solve, S = 12, h = 24), with the experiment's battery.

use criterion::{criterion_group, criterion_main, Criterion};
use mpc_core::battery::{BatteryMpc, BatteryOptions, BatteryParams};
use mpc_core::{solve_dare, LqMpc};
use nalgebra::{DMatrix, DVector};
use std::hint::black_box;

fn robot() -> (DMatrix<f64>, DMatrix<f64>, DMatrix<f64>, DMatrix<f64>) {
    let a = DMatrix::from_row_slice(
        4,
        4,
        &[1., 0., 0.2, 0., 0., 1., 0., 0.2, 0., 0., 1., 0., 0., 0., 0., 1.],
    );
    let b = DMatrix::from_row_slice(4, 2, &[0., 0., 0., 0., 0.2, 0., 0., 0.2]);
    let q = DMatrix::from_diagonal(&DVector::from_vec(vec![1., 1., 0., 0.]));
    (a, b, q, DMatrix::identity(2, 2) * 1e-2)
}

/// Deterministic values in [-1, 1].
fn noise(len: usize, mut s: u64) -> Vec<f64> {
    (0..len)
        .map(|_| {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((s >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
        })
        .collect()
}

fn random_system(n: usize, m: usize) -> (DMatrix<f64>, DMatrix<f64>, DMatrix<f64>, DMatrix<f64>) {
    let a = DMatrix::from_row_slice(n, n, &noise(n * n, 1)) * (1.2 / (n as f64).sqrt());
    let b = DMatrix::from_row_slice(n, m, &noise(n * m, 2));
    (a, b, DMatrix::identity(n, n), DMatrix::identity(m, m))
}

fn benches(c: &mut Criterion) {
    let (a, b, q, r) = robot();
    c.bench_function("dare_4x4_robot", |bch| {
        bch.iter(|| solve_dare(black_box(&a), &b, &q, &r).unwrap())
    });
    let (a30, b30, q30, r30) = random_system(30, 10);
    c.bench_function("dare_30x30", |bch| {
        bch.iter(|| solve_dare(black_box(&a30), &b30, &q30, &r30).unwrap())
    });

    let mpc = LqMpc::new(a, b, q, r, 10).unwrap();
    let x = [0.1, -0.2, 0.3, 0.0];
    let w_hat = noise(10 * 4, 3);
    c.bench_function("act_k10", |bch| {
        bch.iter(|| mpc.act(black_box(&x), &w_hat, 10).unwrap())
    });

    let steps = 240;
    let w = noise(steps * 4, 4);
    let w_hat = noise(steps * 10 * 4, 5);
    c.bench_function("rollout_robot_T240_k10", |bch| {
        bch.iter(|| mpc.rollout(black_box(&[0.0; 4]), &w, &w_hat, steps).unwrap())
    });
}

fn battery(c: &mut Criterion) {
    let h = 24;
    let params = BatteryParams::with_options(h as i64, 20.0, 5.0, BatteryOptions::default()).unwrap();
    let tariff: Vec<f64> = (0..h)
        .map(|t| match t {
            0..=7 => 0.247,
            10 | 11 | 14..=18 => 1.105,
            _ => 0.65,
        })
        .collect();
    let w: Vec<f64> = noise(h, 6).iter().map(|v| 0.12 * v - 0.05).collect();
    let mut mpc = BatteryMpc::new(params).unwrap();
    c.bench_function("battery_solve_h24", |bch| {
        bch.iter(|| mpc.solve(black_box(0.4), &w, &tariff).unwrap())
    });
    let s = 12;
    let w_scen: Vec<f64> = noise(s * h, 7).iter().map(|v| 0.15 * v - 0.04).collect();
    let weights: Vec<f64> = noise(s, 8).iter().map(|v| 1.2 + v).collect();
    c.bench_function("battery_scenarios_s12_h24", |bch| {
        bch.iter(|| {
            mpc.solve_scenarios(black_box(0.4), &w_scen, s, &weights, &tariff)
                .unwrap()
        })
    });
}

criterion_group!(core, benches, battery);
criterion_main!(core);
