use super::*;
use crate::test_util::{noise, robot};

#[test]
fn tailored_gradient_matches_finite_differences() {
    let k = 4;
    let mpc = robot(k as i64);
    let (p, n) = (3, 4);
    let phi = noise(p, 1);
    let theta = noise(p * k * n, 2);
    for h in [k, 2] {
        let ww = noise(h * n, 3);
        let (loss, grad) = mpc.loss_grad_theta(LossKind::Tailored, &ww, h, &phi, &theta).unwrap();
        let eps = 1e-6;
        for i in 0..theta.len() {
            let mut tp = theta.clone();
            let mut tm = theta.clone();
            tp[i] += eps;
            tm[i] -= eps;
            let lp = mpc.loss_grad_theta(LossKind::Tailored, &ww, h, &phi, &tp).unwrap().0;
            let lm = mpc.loss_grad_theta(LossKind::Tailored, &ww, h, &phi, &tm).unwrap().0;
            let fd = (lp - lm) / (2.0 * eps);
            assert!(
                (fd - grad[i]).abs() <= 1e-6 * (1.0 + fd.abs()),
                "i={i} h={h}: fd {fd} vs {}",
                grad[i]
            );
        }
        assert!(loss >= 0.0);
    }
}

#[test]
fn window_loss_agrees_with_regret_terms_for_full_windows() {
    // At the last step of an episode (h = 1 window reaching T − 1), ψ̂ = ψ.
    let k = 3;
    let mpc = robot(k as i64);
    let steps = 3;
    let w = noise(steps * 4, 7);
    let w_hat = noise(steps * k * 4, 8);
    let terms = mpc.regret_terms(&w, &w_hat, steps).unwrap();
    let l0 = mpc.tailored_window_loss(&w, &w_hat[..k * 4], k).unwrap();
    assert!((terms[0] - l0).abs() <= 1e-12 * (1.0 + l0));
}

#[test]
fn online_stays_in_the_ball_and_rejects_bad_input() {
    let k = 3;
    let mpc = robot(k as i64);
    let (steps, p) = (50, 2);
    let w = noise(steps * 4, 9).iter().map(|v| 5.0 * v).collect::<Vec<_>>();
    let phi = vec![1.0; steps * p];
    let theta0 = vec![0.0; p * k * 4];
    for kind in [LossKind::Tailored, LossKind::Mse, LossKind::Mae] {
        let run = mpc
            .online_delayed_ogd(kind, &w, &phi, p, steps, &theta0, 0.5, 1.0)
            .unwrap();
        assert!(norm(&run.theta_final) <= 0.5 + 1e-12);
        assert_eq!(run.w_hat.len(), steps * k * 4);
        assert!(run.losses.iter().all(|l| l.is_finite()));
    }
    assert!(matches!(
        mpc.online_delayed_ogd(LossKind::Mse, &w, &phi, p, steps, &theta0, -1.0, 1.0),
        Err(MpcError::InvalidParameter { .. })
    ));
    assert!(matches!(
        mpc.online_delayed_ogd(LossKind::Mse, &w, &phi[1..], p, steps, &theta0, 1.0, 1.0),
        Err(MpcError::Shape { .. })
    ));
    assert!(matches!(
        LossKind::parse("huber"),
        Err(MpcError::InvalidParameter { .. })
    ));
}

#[test]
fn chained_with_one_episode_is_the_single_episode_run_bit_for_bit() {
    let k = 4;
    let mpc = robot(k as i64);
    let (steps, p, n) = (37, 3, 4);
    let w: Vec<f64> = noise(steps * n, 31).iter().map(|v| 4.0 * v).collect();
    let phi = noise(steps * p, 32);
    let theta0: Vec<f64> = noise(p * k * n, 33).iter().map(|v| 0.01 * v).collect();
    for kind in [LossKind::Tailored, LossKind::Mse, LossKind::Mae] {
        let single = mpc
            .online_delayed_ogd(kind, &w, &phi, p, steps, &theta0, 0.3, 2.0)
            .unwrap();
        let chained = mpc
            .online_delayed_ogd_chained(kind, &w, &phi, p, &[steps], &theta0, 0.3, 2.0)
            .unwrap();
        // PartialEq on f64 vectors: exact equality, not a tolerance
        assert_eq!(single, chained, "{kind:?}");
    }
}

#[test]
fn chained_equals_naive_loop_with_truncated_windows() {
    // The textbook form: keep θ_0..θ_T, l_s = ∇L_s(θ_s) from loss_grad_theta, then
    // θ_{t+1} = Π(θ_t − η_t l_{t−k+1}); windows cut at each episode's end; η in global time.
    // One episode of 40 steps is the single-episode loop (see the bit-for-bit test above).
    for lengths in [&[7usize, 2, 12, 9][..], &[40][..]] {
        chained_vs_naive(lengths);
    }
}

fn chained_vs_naive(lengths: &[usize]) {
    let k = 4;
    let mpc = robot(k as i64);
    let (p, n) = (2, 4);
    let steps: usize = lengths.iter().sum();
    let w: Vec<f64> = noise(steps * n, 41).iter().map(|v| 3.0 * v).collect();
    let phi: Vec<f64> = noise(steps * p, 42).iter().map(|v| v.abs()).collect();
    let mut ends = vec![];
    let mut st = 0;
    for &l in lengths {
        ends.extend(vec![st + l; l]);
        st += l;
    }
    let (radius, gb) = (0.4, 2.0);
    for kind in [LossKind::Tailored, LossKind::Mse, LossKind::Mae] {
        let run = mpc
            .online_delayed_ogd_chained(kind, &w, &phi, p, lengths, &vec![0.0; p * k * n], radius, gb)
            .unwrap();
        let mut thetas = vec![vec![0.0; p * k * n]];
        for t in 0..steps {
            let mut th = thetas[t].clone();
            if t + 1 >= k {
                let s = t + 1 - k;
                let hs = k.min(ends[s] - s);
                let (_, g) = mpc
                    .loss_grad_theta(kind, &w[s * n..(s + hs) * n], hs, &phi[s * p..(s + 1) * p], &thetas[s])
                    .unwrap();
                let eta = 2.0 * radius / (gb * (2.0 * (2.0 * k as f64 - 1.0) * (t + 1) as f64).sqrt());
                th.iter_mut().zip(&g).for_each(|(a, b)| *a -= eta * b);
                let nr = norm(&th);
                if nr > radius {
                    th.iter_mut().for_each(|a| *a *= radius / nr);
                }
            }
            thetas.push(th);
        }
        for t in 0..steps {
            let h = k.min(ends[t] - t);
            let mut wh = vec![0.0; k * n];
            mpc.predict_into(&phi[t * p..(t + 1) * p], &thetas[t], h, &mut wh);
            for (i, &v) in wh.iter().enumerate() {
                assert!((v - run.w_hat[t * k * n + i]).abs() <= 1e-13, "{kind:?} t={t} i={i}");
            }
            let (l, g) = mpc
                .loss_grad_theta(kind, &w[t * n..(t + h) * n], h, &phi[t * p..(t + 1) * p], &thetas[t])
                .unwrap();
            assert!((l - run.losses[t]).abs() <= 1e-12 * (1.0 + l.abs()), "{kind:?} t={t}");
            assert!((norm(&g) - run.grad_norms[t]).abs() <= 1e-12 * (1.0 + norm(&g)));
        }
        let last = &thetas[steps];
        assert!(last.iter().zip(&run.theta_final).all(|(a, b)| (a - b).abs() <= 1e-13));
    }
}

#[test]
fn chained_rejects_bad_episode_lengths() {
    let k = 3;
    let mpc = robot(k as i64);
    let (steps, p, n) = (10, 2, 4);
    let w = noise(steps * n, 51);
    let phi = vec![1.0; steps * p];
    let th0 = vec![0.0; p * k * n];
    let run =
        |lengths: &[usize]| mpc.online_delayed_ogd_chained(LossKind::Tailored, &w, &phi, p, lengths, &th0, 1.0, 1.0);
    assert!(matches!(run(&[]), Err(MpcError::InvalidParameter { .. })));
    assert!(matches!(run(&[5, 0, 5]), Err(MpcError::InvalidParameter { .. })));
    assert!(matches!(run(&[usize::MAX, 2]), Err(MpcError::InvalidParameter { .. })));
    assert!(matches!(run(&[4, 5]), Err(MpcError::Shape { ref arg, .. }) if arg == "episode_lengths"));
    assert!(run(&[4, 6]).is_ok());
    let (l, g) = mpc
        .loss_grad_prediction(LossKind::Tailored, &w[..2 * n], 2, &vec![0.0; 2 * n])
        .unwrap();
    assert!((l - mpc.tailored_window_loss(&w[..2 * n], &vec![0.0; 2 * n], 2).unwrap()).abs() <= 1e-12);
    assert_eq!(g.len(), 2 * n);
    assert!(matches!(
        mpc.loss_grad_prediction(LossKind::Mse, &w[..2 * n], 2, &vec![0.0; n]),
        Err(MpcError::Shape { .. })
    ));
}

#[test]
fn tailored_discrepancy_equals_gradient_gap() {
    // LD_t = ‖∇L_t − ∇ψ_t'Hψ_t‖ with ψ_t the untruncated term: check against a direct
    // evaluation of both gradients at a random θ (the gap is θ-independent).
    let k = 3;
    let mpc = robot(k as i64);
    let (steps, n, p) = (12, 4, 2);
    let w = noise(steps * n, 11);
    let phi = noise(steps * p, 12);
    let theta = noise(p * k * n, 13);
    let v = mpc.disturbance_sums(&w, steps).unwrap();
    let norms: Vec<f64> = (0..steps).map(|t| norm(&phi[t * p..(t + 1) * p])).collect();
    let ld = mpc.tailored_loss_discrepancy(&w, &norms, steps).unwrap();
    let t = 2;
    let ph = &phi[t * p..(t + 1) * p];
    let mut wh = vec![0.0; k * n];
    mpc.predict_into(ph, &theta, k, &mut wh);
    // ψ_t and ψ̂_t
    let mut psi = v[t * n..(t + 1) * n].to_vec();
    let mut psihat = vec![0.0; n];
    for j in 0..k {
        let neg: Vec<f64> = wh[j * n..(j + 1) * n].to_vec();
        gemv_acc(&mut psi, mpc.theory_ftp(j), &neg, -1.0);
        let e: Vec<f64> = (0..n).map(|l| w[(t + j) * n + l] - wh[j * n + l]).collect();
        gemv_acc(&mut psihat, mpc.theory_ftp(j), &e, 1.0);
    }
    let mut diff = vec![0.0; n];
    for l in 0..n {
        diff[l] = psi[l] - psihat[l];
    }
    let mut hd = vec![0.0; n];
    gemv_acc(&mut hd, &mpc.h_rm, &diff, 1.0);
    let mut sq = 0.0;
    for j in 0..k {
        let mut g = vec![0.0; n];
        gemv_t_acc(&mut g, mpc.theory_ftp(j), &hd, 2.0);
        sq += g.iter().map(|x| x * x).sum::<f64>();
    }
    let direct = norm(ph) * sq.sqrt();
    assert!(
        (direct - ld[t]).abs() <= 1e-10 * (1.0 + direct),
        "{direct} vs {}",
        ld[t]
    );
    assert_eq!(ld[steps - 1], 0.0);
}
