use super::layout::Layout;
use super::matrices::{constraint_matrix, cost_matrix, fill_cost};
use super::*;
use crate::error::{MpcError, Result};

fn params(h: usize) -> BatteryParams {
    let opts = BatteryOptions {
        efficiency: Some(0.95),
        spill_penalty: Some(0.01),
        regularization: Some(1e-3),
        ..Default::default()
    };
    BatteryParams::with_options(h as i64, 13.5, 5.0, opts).unwrap()
}

fn lcg(seed: &mut u64) -> f64 {
    *seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
    ((*seed >> 11) as f64) / ((1u64 << 53) as f64)
}

#[test]
fn matrices_are_well_formed() {
    for h in [1, 2, 5, 24] {
        for s in [1, 2, 7] {
            let l = Layout { s, h };
            let a = constraint_matrix(l, 0.3);
            a.check_format().unwrap();
            // per scenario: step 0 has 7 entries (g, x: two bounds and the spill row each; the
            // shared u_0's spill entry), a later step 9 plus its link x_τ → spill row τ+1;
            // u_0's two bound entries once
            assert_eq!(a.nnz(), s * (7 + 10 * (h - 1)) + 2, "s={s} h={h}");
            assert_eq!((a.m, a.n), (2 + s * (7 * h - 2), 1 + s * (3 * h - 1)));
            let p = cost_matrix(l, &vec![1.0; 1 + s * (h - 1)]);
            p.check_format().unwrap();
            assert_eq!(p.nnz(), 1 + s * (h - 1));
        }
    }
}

#[test]
fn one_scenario_layout_is_the_interleaved_single_qp() {
    // u_0 g_0 x_1 u_1 g_1 x_2 ...: variable 3τ + k; rows −u, u, −g, g, spill, −x, x at 7τ + k.
    let l = Layout { s: 1, h: 5 };
    for tau in 0..5 {
        assert_eq!(l.vars(0, tau), (3 * tau, 3 * tau + 1, 3 * tau + 2));
        assert_eq!(l.row(0, tau), 7 * tau + if tau == 0 { 2 } else { 0 });
    }
}

#[test]
fn substituted_objective_equals_the_plan_cost() {
    // q'z + z'Pz/2 plus the dropped constant λ Σ_s p_s (x_0 + Σ_τ ŵ^s_τ) is the objective.
    let h = 6;
    let prm = params(h);
    let l = Layout { s: 2, h };
    let mut seed = 3u64;
    let w: Vec<f64> = (0..2 * h).map(|_| 0.4 * (lcg(&mut seed) - 0.55)).collect();
    let c: Vec<f64> = (0..h).map(|_| 0.2 + lcg(&mut seed)).collect();
    let p = [0.3, 0.7];
    let mut mpc = BatteryMpc::new(prm).unwrap();
    let plan = mpc.solve_scenarios(0.4, &w, 2, &p, &c).unwrap();
    let (mut q, mut pv) = (vec![0.0; l.n_vars()], vec![0.0; 1 + 2 * (h - 1)]);
    fill_cost(&prm, l, &p, &c, &mut q, &mut pv);
    let mut z = vec![0.0; l.n_vars()];
    for s in 0..2 {
        for tau in 0..h {
            let (u, g, x) = l.vars(s, tau);
            z[u] = plan.u[s * h + tau];
            z[g] = plan.grid_serve[s * h + tau];
            z[x] = plan.soc[s * (h + 1) + tau + 1];
        }
    }
    let pmat = cost_matrix(l, &pv);
    let quad: f64 = (0..pmat.n)
        .map(|j| pmat.nzval[pmat.colptr[j]..pmat.colptr[j + 1]].iter().sum::<f64>() * z[j] * z[j])
        .sum();
    let lin: f64 = q.iter().zip(&z).map(|(a, b)| a * b).sum();
    let constant: f64 = (0..2)
        .map(|s| p[s] * prm.spill_penalty * (0.4 + w[s * h..(s + 1) * h].iter().sum::<f64>()))
        .sum();
    assert!(
        (lin + 0.5 * quad + constant - plan.cost).abs() < 1e-9,
        "{} vs {}",
        lin + 0.5 * quad + constant,
        plan.cost
    );
}

#[test]
fn plan_is_feasible_and_beats_the_zero_plan() {
    let mut seed = 7u64;
    for h in [1, 3, 24] {
        let prm = params(h);
        let mut mpc = BatteryMpc::new(prm).unwrap();
        for _ in 0..20 {
            let soc = lcg(&mut seed);
            let w: Vec<f64> = (0..h).map(|_| 0.4 * (lcg(&mut seed) - 0.55)).collect();
            let c: Vec<f64> = (0..h).map(|_| 0.2 + lcg(&mut seed)).collect();
            let p = mpc.solve(soc, &w, &c).unwrap();
            assert_eq!(p.info.status, PlanStatus::Solved, "{}", p.info.solver_status);
            let ke = prm.kappa() * prm.efficiency;
            for (t, &wt) in w.iter().enumerate() {
                let next = p.soc[t] + ke * p.u[t] + wt + p.grid_serve[t] - p.spill[t];
                assert!(
                    (next - p.soc[t + 1]).abs() < 1e-6,
                    "dynamics residual {}",
                    next - p.soc[t + 1]
                );
                assert!(p.grid_serve[t] <= (-wt).max(0.0) + 1e-12);
            }
            let zero = complete_plan(&prm, soc, &vec![0.0; h], &w, &c, PlanStatus::FallbackZero);
            assert!(p.cost <= zero.cost + 1e-6, "{} > {}", p.cost, zero.cost);
        }
    }
}

#[test]
fn scenario_plan_is_feasible_and_consistent() {
    let mut seed = 11u64;
    let h = 12;
    let prm = params(h);
    let ke = prm.kappa() * prm.efficiency;
    let mut mpc = BatteryMpc::new(prm).unwrap();
    for s in [1, 2, 5] {
        let soc = lcg(&mut seed);
        let w: Vec<f64> = (0..s * h).map(|_| 0.4 * (lcg(&mut seed) - 0.55)).collect();
        let p: Vec<f64> = (0..s).map(|_| lcg(&mut seed) + 0.1).collect();
        let c: Vec<f64> = (0..h).map(|_| 0.2 + lcg(&mut seed)).collect();
        let plan = mpc.solve_scenarios(soc, &w, s, &p, &c).unwrap();
        assert_eq!(plan.info.status, PlanStatus::Solved, "{}", plan.info.solver_status);
        assert!((plan.weights.iter().sum::<f64>() - 1.0).abs() < 1e-15);
        let mut expected = 0.0;
        for k in 0..s {
            assert_eq!(plan.u[k * h], plan.u0);
            assert_eq!(plan.soc[k * (h + 1)], soc);
            for t in 0..h {
                let (x0, x1) = (plan.soc[k * (h + 1) + t], plan.soc[k * (h + 1) + t + 1]);
                let next =
                    x0 + ke * plan.u[k * h + t] + w[k * h + t] + plan.grid_serve[k * h + t] - plan.spill[k * h + t];
                assert!(
                    (next - x1).abs() < 1e-6,
                    "scenario {k} step {t}: residual {}",
                    next - x1
                );
            }
            expected += plan.weights[k] * plan.scenario_costs[k];
        }
        assert!((expected - plan.cost).abs() <= 1e-12 * plan.cost.abs().max(1.0));
        // Sharing u0 can only cost: the plan never beats the perfect-information bound
        // Σ p_s J*_s (each scenario solved on its own).
        let mut bound = 0.0;
        for k in 0..s {
            bound += plan.weights[k] * mpc.solve(soc, &w[k * h..(k + 1) * h], &c).unwrap().cost;
        }
        assert!(plan.cost >= bound - 1e-7, "{} < {}", plan.cost, bound);
    }
}

#[test]
fn one_scenario_equals_solve_and_zero_weights_drop_out() {
    let mut seed = 5u64;
    let h = 24;
    let mut mpc = BatteryMpc::new(params(h)).unwrap();
    for _ in 0..5 {
        let soc = lcg(&mut seed);
        let w: Vec<f64> = (0..3 * h).map(|_| 0.4 * (lcg(&mut seed) - 0.55)).collect();
        let c: Vec<f64> = (0..h).map(|_| 0.2 + lcg(&mut seed)).collect();
        let single = mpc.solve(soc, &w[h..2 * h], &c).unwrap();
        let one = mpc.solve_scenarios(soc, &w[h..2 * h], 1, &[3.0], &c).unwrap();
        assert_eq!(one.u, single.u);
        assert_eq!(one.cost, single.cost);
        let masked = mpc.solve_scenarios(soc, &w, 3, &[0.0, 2.0, 0.0], &c).unwrap();
        assert_eq!(masked.u0, single.u[0]);
        assert_eq!(masked.cost, single.cost);
        assert_eq!(masked.scenario_costs[1], single.cost);
        assert_eq!(&masked.u[h..2 * h], &single.u[..]);
        assert_eq!(masked.weights, vec![0.0, 1.0, 0.0]);
        // zero-weight rows are feasible plans that start with u0
        assert_eq!(masked.u[0], masked.u0);
        assert!(masked.soc.iter().all(|v| (0.0..=1.0).contains(v)));
    }
}

#[test]
fn failure_falls_back_without_nan() {
    let mut prm = params(24);
    let mut good = BatteryMpc::new(prm).unwrap();
    let w: Vec<f64> = (0..24).map(|t| if t < 8 { -0.05 } else { -0.1 }).collect();
    let c: Vec<f64> = (0..24).map(|t| if t < 8 { 0.3 } else { 1.2 }).collect();
    let first = good.solve(0.1, &w, &c).unwrap();
    prm.max_iter = 1;
    let mut bad = BatteryMpc::new(prm).unwrap();
    let p = bad.solve(0.1, &w, &c).unwrap();
    assert_eq!(p.info.status, PlanStatus::FallbackZero);
    assert!(p.u.iter().all(|&v| v == 0.0));
    bad.previous_u = Some(first.u.clone());
    let p = bad.solve(0.1, &w, &c).unwrap();
    assert_eq!(p.info.status, PlanStatus::FallbackShifted);
    assert_eq!(&p.u[..23], &first.u[1..]);
    assert!(p.soc.iter().chain(&p.grid_serve).chain(&p.spill).all(|v| v.is_finite()));
    assert!(p.soc.iter().all(|v| (0.0..=1.0).contains(v)));
    // scenarios: the same fallback, per scenario
    bad.reset();
    let w2: Vec<f64> = w.iter().chain(w.iter()).map(|v| v * 1.5).collect();
    let sp = bad.solve_scenarios(0.1, &w2, 2, &[1.0, 1.0], &c).unwrap();
    assert_eq!(sp.info.status, PlanStatus::FallbackZero);
    assert_eq!(sp.u0, 0.0);
    assert!(sp.soc.iter().all(|v| (0.0..=1.0).contains(v) && v.is_finite()));
    bad.previous_u = Some(first.u.clone());
    let sp = bad.solve_scenarios(0.1, &w2, 2, &[1.0, 1.0], &c).unwrap();
    assert_eq!(sp.info.status, PlanStatus::FallbackShifted);
    assert_eq!(sp.u0, first.u[1]);
}

#[test]
fn defaults_and_ranges_live_in_the_params() {
    let p = BatteryParams::new(4, 10.0, 2.0).unwrap();
    assert_eq!(
        (p.dt_h, p.efficiency, p.spill_penalty, p.regularization, p.max_iter),
        (1.0, 0.95, 0.01, 1e-3, 200)
    );
    let with = |opts: BatteryOptions| BatteryParams::with_options(4, 10.0, 2.0, opts);
    assert!(with(BatteryOptions {
        max_iter: Some(100_000),
        ..Default::default()
    })
    .is_ok());
    for bad in [0, -1, 100_001, i64::MAX] {
        let err = with(BatteryOptions {
            max_iter: Some(bad),
            ..Default::default()
        })
        .unwrap_err();
        assert!(
            matches!(&err, MpcError::InvalidParameter { arg, .. } if arg == "max_iter"),
            "{err}"
        );
    }
    let mut hand = p;
    hand.max_iter = 200_000;
    assert!(hand.validate().is_err());
    assert!(BatteryMpc::new(hand).is_err());
}

#[test]
fn bad_inputs_are_typed_errors() {
    let with = |h: i64, cap: f64, eta: f64| {
        BatteryParams::with_options(
            h,
            cap,
            1.0,
            BatteryOptions {
                efficiency: Some(eta),
                ..Default::default()
            },
        )
    };
    assert!(matches!(with(0, 1.0, 0.9), Err(MpcError::InvalidHorizon { .. })));
    assert!(matches!(with(3, 0.0, 0.9), Err(MpcError::InvalidParameter { .. })));
    assert!(matches!(with(3, 1.0, 1.1), Err(MpcError::InvalidParameter { .. })));
    let mut mpc = BatteryMpc::new(params(3)).unwrap();
    assert!(matches!(
        mpc.solve(1.5, &[0.0; 3], &[1.0; 3]),
        Err(MpcError::InvalidParameter { .. })
    ));
    assert!(matches!(
        mpc.solve(0.5, &[0.0; 2], &[1.0; 3]),
        Err(MpcError::Shape { .. })
    ));
    assert!(matches!(
        mpc.solve(0.5, &[0.0; 3], &[1.0, f64::NAN, 1.0]),
        Err(MpcError::NonFinite { .. })
    ));
    let arg_of = |r: Result<ScenarioPlan>| match r.unwrap_err() {
        MpcError::Shape { arg, .. } | MpcError::NonFinite { arg, .. } | MpcError::InvalidParameter { arg, .. } => arg,
        other => panic!("unexpected {other}"),
    };
    let w = [0.0; 6];
    assert_eq!(arg_of(mpc.solve_scenarios(0.5, &[], 0, &[], &[1.0; 3])), "w_scen");
    assert_eq!(
        arg_of(mpc.solve_scenarios(0.5, &w[..5], 2, &[1.0, 1.0], &[1.0; 3])),
        "w_scen"
    );
    assert_eq!(arg_of(mpc.solve_scenarios(0.5, &w, 2, &[1.0], &[1.0; 3])), "weights");
    assert_eq!(
        arg_of(mpc.solve_scenarios(0.5, &w, 2, &[1.0, -0.1], &[1.0; 3])),
        "weights"
    );
    assert_eq!(
        arg_of(mpc.solve_scenarios(0.5, &w, 2, &[0.0, 0.0], &[1.0; 3])),
        "weights"
    );
    assert_eq!(
        arg_of(mpc.solve_scenarios(0.5, &w, 2, &[1.0, f64::NAN], &[1.0; 3])),
        "weights"
    );
    assert_eq!(
        arg_of(mpc.solve_scenarios(0.5, &w, 2, &[1.0, 1.0], &[1.0; 4])),
        "prices"
    );
    assert_eq!(arg_of(mpc.solve_scenarios(2.0, &w, 2, &[1.0, 1.0], &[1.0; 3])), "soc");
    let mut wn = w;
    wn[4] = f64::INFINITY;
    assert_eq!(
        arg_of(mpc.solve_scenarios(0.5, &wn, 2, &[1.0, 1.0], &[1.0; 3])),
        "w_scen"
    );
    // huge finite weights normalise without overflow
    let p = mpc
        .solve_scenarios(0.5, &w, 2, &[f64::MAX, f64::MAX], &[1.0; 3])
        .unwrap();
    assert_eq!(p.weights, vec![0.5, 0.5]);
}
