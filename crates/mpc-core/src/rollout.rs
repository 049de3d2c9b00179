//! Closed-loop rollouts of an `LqMpc`: single episodes, parallel batches, the offline optimum
//! `J*` and the per-step cost-gap terms `psi_t' H psi_t` (Yu et al. 2022).
//!
//! Layouts (row-major, flat): `x0` (n), `w` (T x n), `w_hat` (T x k x n) with
//! `w_hat[t, j] = w_hat_{t+j|t}`; entries with `t + j > T - 1` are ignored.

use rayon::prelude::*;

use crate::error::{check_finite, check_finite_at, check_len, check_result, MpcError, Result};
use crate::fixed_kernel::fixed_episode;
use crate::linalg::{gemv_acc, quad_form};
use crate::lq_mpc::LqMpc;

/// One closed-loop episode.
#[derive(Debug, Clone, PartialEq)]
pub struct Rollout {
    /// (T+1) x n
    pub states: Vec<f64>,
    /// T x m
    pub inputs: Vec<f64>,
    /// T: `x_t'Qx_t + u_t'Ru_t`
    pub stage_costs: Vec<f64>,
    /// sum of stage costs plus `x_T' P x_T`
    pub total_cost: f64,
}

impl LqMpc {
    fn check_episode(&self, x0: &[f64], w: &[f64], w_hat: Option<&[f64]>, steps: usize) -> Result<()> {
        let (n, k) = (self.n, self.horizon);
        check_len("x0", x0.len(), &[n], "state dimension n")?;
        check_len("w", w.len(), &[steps, n], "T x n")?;
        check_finite("x0", x0)?;
        check_finite("w", w)?;
        if let Some(w_hat) = w_hat {
            check_len("w_hat", w_hat.len(), &[steps, k, n], "T x k x n")?;
            check_finite("w_hat", w_hat)?;
        }
        Ok(())
    }

    /// Number of predictions used at step t of a T-step episode: `min(k, T - t)`.
    #[inline]
    fn used(&self, t: usize, steps: usize) -> usize {
        self.horizon.min(steps - t)
    }

    /// Runs the closed loop for `steps` = T steps.
    pub fn rollout(&self, x0: &[f64], w: &[f64], w_hat: &[f64], steps: usize) -> Result<Rollout> {
        self.check_episode(x0, w, Some(w_hat), steps)?;
        let r = self
            .rollout_unchecked(x0, w, w_hat, steps, true)
            .1
            .expect("record=true");
        check_result("rollout", &r.states)?;
        check_result("rollout", &r.inputs)?;
        check_result("rollout", &r.stage_costs)?;
        check_result("rollout", &[r.total_cost])?;
        Ok(r)
    }

    /// The episode loop; returns the total cost and, when `record`, the full trajectory.
    fn rollout_unchecked(
        &self,
        x0: &[f64],
        w: &[f64],
        w_hat: &[f64],
        steps: usize,
        record: bool,
    ) -> (f64, Option<Rollout>) {
        if let Some(out) = fixed_episode(self, x0, w, w_hat, steps, record) {
            return out;
        }
        self.rollout_generic(x0, w, w_hat, steps, record)
    }

    /// The episode loop for any (n, m).
    pub(crate) fn rollout_generic(
        &self,
        x0: &[f64],
        w: &[f64],
        w_hat: &[f64],
        steps: usize,
        record: bool,
    ) -> (f64, Option<Rollout>) {
        let (n, m, k) = (self.n, self.m, self.horizon);
        let mut x = x0.to_vec();
        let mut x_next = vec![0.0; n];
        let mut u = vec![0.0; m];
        let mut rec = record.then(|| Rollout {
            states: Vec::with_capacity((steps + 1) * n),
            inputs: Vec::with_capacity(steps * m),
            stage_costs: Vec::with_capacity(steps),
            total_cost: 0.0,
        });
        if let Some(r) = rec.as_mut() {
            r.states.extend_from_slice(&x);
        }
        let mut total = 0.0;
        for t in 0..steps {
            let h = self.used(t, steps);
            let preds = &w_hat[t * k * n..t * k * n + h * n];
            self.act_into(&x, preds, h, &mut u);
            let stage = quad_form(&self.q_rm, &x) + quad_form(&self.r_rm, &u);
            total += stage;
            x_next.copy_from_slice(&w[t * n..(t + 1) * n]);
            gemv_acc(&mut x_next, &self.a_rm, &x, 1.0);
            gemv_acc(&mut x_next, &self.b_rm, &u, 1.0);
            std::mem::swap(&mut x, &mut x_next);
            if let Some(r) = rec.as_mut() {
                r.states.extend_from_slice(&x);
                r.inputs.extend_from_slice(&u);
                r.stage_costs.push(stage);
            }
        }
        total += quad_form(&self.p_rm, &x);
        if let Some(r) = rec.as_mut() {
            r.total_cost = total;
        }
        (total, rec)
    }

    /// Total costs of `episodes` independent episodes, run in parallel on the rayon pool
    /// (`threads` = Some(t) uses a pool of t threads). Layouts: x0 (E x n), w (E x T x n),
    /// w_hat (E x T x k x n).
    pub fn rollout_batch(
        &self,
        x0: &[f64],
        w: &[f64],
        w_hat: &[f64],
        episodes: usize,
        steps: usize,
        threads: Option<usize>,
    ) -> Result<Vec<f64>> {
        let (n, k) = (self.n, self.horizon);
        check_len("x0", x0.len(), &[episodes, n], "E x n")?;
        check_len("w", w.len(), &[episodes, steps, n], "E x T x n")?;
        check_len("w_hat", w_hat.len(), &[episodes, steps, k, n], "E x T x k x n")?;
        // Each episode checks its own slices inside the parallel map: a serial scan of a large
        // batch (w_hat is E*T*k*n values) would cap the speed-up of the threads.
        let run = || -> Result<Vec<f64>> {
            (0..episodes)
                .into_par_iter()
                .map(|e| {
                    let xe = &x0[e * n..(e + 1) * n];
                    let we = &w[e * steps * n..(e + 1) * steps * n];
                    let whe = &w_hat[e * steps * k * n..(e + 1) * steps * k * n];
                    check_finite_at("x0", xe, e * n)?;
                    check_finite_at("w", we, e * steps * n)?;
                    check_finite_at("w_hat", whe, e * steps * k * n)?;
                    Ok(self.rollout_unchecked(xe, we, whe, steps, false).0)
                })
                .collect()
        };
        let costs = match threads {
            None => run(),
            Some(t) if t == 0 || t > 1024 => {
                return Err(MpcError::param(
                    "threads",
                    format!("must be between 1 and 1024, got {t}"),
                ))
            }
            Some(t) => {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(t)
                    .build()
                    .map_err(|e| MpcError::Internal(format!("thread pool: {e}")))?;
                pool.install(run)
            }
        }?;
        check_result("rollout_batch", &costs)?;
        Ok(costs)
    }

    /// `v_t = sum_{tau >= t} (F')^{tau - t} P w_tau` for t = 0..T (v_T = 0), (T+1) x n.
    fn future_sums(&self, w: &[f64], steps: usize) -> Vec<f64> {
        let n = self.n;
        let mut v = vec![0.0; (steps + 1) * n];
        for t in (0..steps).rev() {
            let (head, tail) = v.split_at_mut((t + 1) * n);
            let vt = &mut head[t * n..];
            gemv_acc(vt, &self.p_rm, &w[t * n..(t + 1) * n], 1.0);
            gemv_acc(vt, &self.ft_rm, &tail[..n], 1.0);
        }
        v
    }

    /// Offline optimum `J*`: the same law with every future disturbance known.
    pub fn optimal_cost(&self, x0: &[f64], w: &[f64], steps: usize) -> Result<f64> {
        self.check_episode(x0, w, None, steps)?;
        let (n, m) = (self.n, self.m);
        let v = self.future_sums(w, steps);
        let mut x = x0.to_vec();
        let mut x_next = vec![0.0; n];
        let mut u = vec![0.0; m];
        let mut total = 0.0;
        for t in 0..steps {
            u.iter_mut().for_each(|e| *e = 0.0);
            gemv_acc(&mut u, &self.k_rm, &x, -1.0);
            gemv_acc(&mut u, &self.sinv_bt_rm, &v[t * n..(t + 1) * n], -1.0);
            total += quad_form(&self.q_rm, &x) + quad_form(&self.r_rm, &u);
            x_next.copy_from_slice(&w[t * n..(t + 1) * n]);
            gemv_acc(&mut x_next, &self.a_rm, &x, 1.0);
            gemv_acc(&mut x_next, &self.b_rm, &u, 1.0);
            std::mem::swap(&mut x, &mut x_next);
        }
        let total = total + quad_form(&self.p_rm, &x);
        check_result("optimal_cost", &[total])?;
        Ok(total)
    }

    /// Per-step cost-gap terms `psi_t' H psi_t` (T), with
    /// `psi_t = v_t - sum_{j < min(k, T-t)} (F')^j P w_hat_{t+j|t}`; their sum equals
    /// `rollout(...).total_cost - optimal_cost(...)` for every x0.
    pub fn regret_terms(&self, w: &[f64], w_hat: &[f64], steps: usize) -> Result<Vec<f64>> {
        let (n, k) = (self.n, self.horizon);
        check_len("w", w.len(), &[steps, n], "T x n")?;
        check_len("w_hat", w_hat.len(), &[steps, k, n], "T x k x n")?;
        check_finite("w", w)?;
        check_finite("w_hat", w_hat)?;
        let v = self.future_sums(w, steps);
        let mut psi = vec![0.0; n];
        let mut out = Vec::with_capacity(steps);
        for t in 0..steps {
            psi.copy_from_slice(&v[t * n..(t + 1) * n]);
            for j in 0..self.used(t, steps) {
                let base = (t * k + j) * n;
                gemv_acc(
                    &mut psi,
                    &self.ftp_rm[j * n * n..(j + 1) * n * n],
                    &w_hat[base..base + n],
                    -1.0,
                );
            }
            out.push(quad_form(&self.h_rm, &psi));
        }
        check_result("regret_terms", &out)?;
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::{noise, robot};

    #[test]
    fn cost_gap_identity_holds() {
        let mpc = robot(5);
        let steps = 60;
        let w = noise(steps * 4, 1);
        let w_hat: Vec<f64> = noise(steps * 5 * 4, 2).iter().map(|v| 0.5 * v).collect();
        let x0 = [0.3, -0.1, 0.0, 0.2];
        let r = mpc.rollout(&x0, &w, &w_hat, steps).unwrap();
        let j_star = mpc.optimal_cost(&x0, &w, steps).unwrap();
        let gap: f64 = mpc.regret_terms(&w, &w_hat, steps).unwrap().iter().sum();
        assert!(
            ((r.total_cost - j_star) - gap).abs() <= 1e-9 * r.total_cost,
            "{} vs {}",
            r.total_cost - j_star,
            gap
        );
        assert_eq!(r.states.len(), (steps + 1) * 4);
    }

    #[test]
    fn exact_predictions_with_long_horizon_reach_the_optimum() {
        let steps = 30;
        let mpc = robot(steps as i64);
        let w = noise(steps * 4, 3);
        let mut w_hat = vec![0.0; steps * steps * 4];
        for t in 0..steps {
            for j in 0..steps - t {
                w_hat[(t * steps + j) * 4..(t * steps + j + 1) * 4].copy_from_slice(&w[(t + j) * 4..(t + j + 1) * 4]);
            }
        }
        let x0 = [1.0, 0.0, 0.0, 0.0];
        let r = mpc.rollout(&x0, &w, &w_hat, steps).unwrap();
        let j_star = mpc.optimal_cost(&x0, &w, steps).unwrap();
        assert!((r.total_cost - j_star).abs() <= 1e-10 * j_star);
    }

    #[test]
    fn batch_equals_single_episodes() {
        let mpc = robot(4);
        let (episodes, steps) = (7, 25);
        let x0 = noise(episodes * 4, 4);
        let w = noise(episodes * steps * 4, 5);
        let w_hat = noise(episodes * steps * 4 * 4, 6);
        let costs = mpc.rollout_batch(&x0, &w, &w_hat, episodes, steps, Some(2)).unwrap();
        for e in 0..episodes {
            let single = mpc
                .rollout(
                    &x0[e * 4..(e + 1) * 4],
                    &w[e * steps * 4..(e + 1) * steps * 4],
                    &w_hat[e * steps * 16..(e + 1) * steps * 16],
                    steps,
                )
                .unwrap();
            assert_eq!(single.total_cost, costs[e]);
        }
    }

    #[test]
    fn shape_errors_name_the_argument() {
        let mpc = robot(3);
        let err = mpc.rollout(&[0.0; 4], &[0.0; 8], &[0.0; 5], 2).unwrap_err();
        assert!(matches!(err, MpcError::Shape { ref arg, .. } if arg == "w_hat"));
    }
}
