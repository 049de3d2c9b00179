//! Theory mode (Theorem 1, Corollary 1 of the paper): the affine L2D `g_θ(c) = Φ(c) θ`, the
//! tailored loss `L_t = ψ̂_t' H ψ̂_t` with its closed-form gradient, and the delayed, projected
//! online gradient update `θ_{t+1} = Π(θ_t − η_t ∇L_{t−k+1}(θ_{t−k+1}))`.
//!
//! Parametrisation (row-major, flat): the context of step t is a feature vector `φ_t` (p);
//! `θ` is p × k × n and the prediction made at time t of `w_{t+j}` is
//! `ŵ_{t+j|t} = Σ_i φ_{t,i} θ[i, j, :]` (the paper's `g_θ^{(j+1)}(c_t)`: every prediction of the
//! window is made from the context of the *current* step). So `Φ(c_t) = φ_t' ⊗ I_{kn}` and
//! `∇_θ L = φ_t ⊗ ∇_ŵ L` — the gradient with respect to the k predictions, spread over the
//! features. That is why only `∇_ŵ` is written out per loss below.
//!
//! Tailored loss with `M_j = (F')^j P`, `h = min(k, T − t)` and `e_j = w_{t+j} − ŵ_{t+j|t}`:
//! `ψ̂ = Σ_{j<h} M_j e_j`, `L = ψ̂' H ψ̂`, `∇_{ŵ_j} L = −2 M_j' H ψ̂ = −2 P F^j H ψ̂`.
//! MSE: `L = Σ_{j<h} ‖e_j‖²`, `∇_{ŵ_j} = −2 e_j`. MAE: `L = Σ_{j<h} ‖e_j‖₁`, `∇_{ŵ_j} = −sign(e_j)`
//! (a subgradient, sign(0) = 0).
//!
//! The update never needs the plant state: `∇L_s(θ_s)` depends on `θ_s` only through the
//! predictions `ŵ_{·|s}` made at step s, which the loop keeps, so no θ history is stored.

use rayon::prelude::*;

use crate::error::{check_finite, check_len, MpcError, Result};
use crate::linalg::{gemv_acc, quad_form};
use crate::lq_mpc::LqMpc;

/// The prediction loss driving the online update.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LossKind {
    /// `ψ̂_t' H ψ̂_t` (Corollary 1).
    Tailored,
    /// Sum of squared prediction errors over the window.
    Mse,
    /// Sum of absolute prediction errors over the window.
    Mae,
}

impl LossKind {
    /// Parses `"tailored"`, `"mse"` or `"mae"` (case-insensitive).
    pub fn parse(name: &str) -> Result<Self> {
        match name.to_ascii_lowercase().as_str() {
            "tailored" => Ok(LossKind::Tailored),
            "mse" => Ok(LossKind::Mse),
            "mae" => Ok(LossKind::Mae),
            other => Err(MpcError::param(
                "loss",
                format!("must be one of 'tailored', 'mse', 'mae', got {other:?}"),
            )),
        }
    }
}

/// What the online run returns (one episode).
#[derive(Debug, Clone, PartialEq)]
pub struct OnlineRun {
    /// T x k x n: `w_hat[t, j] = ŵ_{t+j|t}` made with `θ_t` (zero where `t + j > T − 1`).
    pub w_hat: Vec<f64>,
    /// T: `L_t(θ_t)` (horizon truncated to `T − t` at the end of the episode).
    pub losses: Vec<f64>,
    /// T: `‖∇L_t(θ_t)‖`.
    pub grad_norms: Vec<f64>,
    /// p x k x n: `θ_T`, the parameter after the last update.
    pub theta_final: Vec<f64>,
}

/// `y += alpha * M' x` with `M` row-major `x.len() x y.len()`.
#[inline]
fn gemv_t_acc(y: &mut [f64], m: &[f64], x: &[f64], alpha: f64) {
    let cols = y.len();
    for (i, xi) in x.iter().enumerate() {
        let row = &m[i * cols..(i + 1) * cols];
        let s = alpha * xi;
        for (yj, a) in y.iter_mut().zip(row) {
            *yj += s * a;
        }
    }
}

fn norm(v: &[f64]) -> f64 {
    v.iter().map(|x| x * x).sum::<f64>().sqrt()
}

impl LqMpc {
    /// `M_j = (F')^j P` (n x n, row-major), j < horizon.
    #[inline]
    pub(crate) fn theory_ftp(&self, j: usize) -> &[f64] {
        let sz = self.n * self.n;
        &self.ftp_rm[j * sz..(j + 1) * sz]
    }

    /// `v_t = Σ_{τ ≥ t} (F')^{τ−t} P w_τ` for t = 0..T, (T+1) x n with `v_T = 0`: the exact
    /// "future-disturbance" term of the offline optimum, from which `ψ_t = v_t − Σ_j M_j ŵ_{t+j|t}`.
    pub fn disturbance_sums(&self, w: &[f64], steps: usize) -> Result<Vec<f64>> {
        let n = self.n;
        check_len("w", w.len(), &[steps, n], "T x n")?;
        check_finite("w", w)?;
        let mut v = vec![0.0; (steps + 1) * n];
        for t in (0..steps).rev() {
            let (head, tail) = v.split_at_mut((t + 1) * n);
            let vt = &mut head[t * n..];
            gemv_acc(vt, &self.p_rm, &w[t * n..(t + 1) * n], 1.0);
            gemv_acc(vt, &self.ft_rm, &tail[..n], 1.0);
        }
        Ok(v)
    }

    /// Loss and its gradient with respect to the predictions, for one window:
    /// `w_window`, `w_hat` both h x n (h ≤ k) row-major. Writes `∇_ŵ L` (h x n) into `grad`.
    /// No checks (hot path; the public entry points check).
    pub(crate) fn window_loss_grad(
        &self,
        kind: LossKind,
        w_window: &[f64],
        w_hat: &[f64],
        h: usize,
        grad: &mut [f64],
        scratch: &mut [f64],
    ) -> f64 {
        let n = self.n;
        match kind {
            LossKind::Tailored => {
                // scratch = [ψ̂ (n) | Hψ̂ (n) | e_j (n)]
                let (psi, rest) = scratch.split_at_mut(n);
                let (hpsi, e) = rest.split_at_mut(n);
                psi.iter_mut().for_each(|v| *v = 0.0);
                for j in 0..h {
                    for l in 0..n {
                        e[l] = w_window[j * n + l] - w_hat[j * n + l];
                    }
                    gemv_acc(psi, self.theory_ftp(j), e, 1.0);
                }
                hpsi.iter_mut().for_each(|v| *v = 0.0);
                gemv_acc(hpsi, &self.h_rm, psi, 1.0);
                let loss = psi.iter().zip(hpsi.iter()).map(|(a, b)| a * b).sum();
                for j in 0..h {
                    let g = &mut grad[j * n..(j + 1) * n];
                    g.iter_mut().for_each(|v| *v = 0.0);
                    gemv_t_acc(g, self.theory_ftp(j), hpsi, -2.0);
                }
                loss
            }
            LossKind::Mse => {
                let mut loss = 0.0;
                for i in 0..h * n {
                    let e = w_window[i] - w_hat[i];
                    loss += e * e;
                    grad[i] = -2.0 * e;
                }
                loss
            }
            LossKind::Mae => {
                let mut loss = 0.0;
                for i in 0..h * n {
                    let e = w_window[i] - w_hat[i];
                    loss += e.abs();
                    grad[i] = if e > 0.0 {
                        -1.0
                    } else if e < 0.0 {
                        1.0
                    } else {
                        0.0
                    };
                }
                loss
            }
        }
    }

    /// Predictions `ŵ_{t+j|t} = Σ_i φ_i θ[i, j, :]` for j < h into `out` (h x n).
    #[inline]
    fn predict_into(&self, phi: &[f64], theta: &[f64], h: usize, out: &mut [f64]) {
        let (n, k) = (self.n, self.horizon);
        out[..h * n].iter_mut().for_each(|v| *v = 0.0);
        for (i, &f) in phi.iter().enumerate() {
            if f == 0.0 {
                continue; // one-hot features: most rows are skipped
            }
            let block = &theta[i * k * n..i * k * n + h * n];
            for (o, b) in out[..h * n].iter_mut().zip(block) {
                *o += f * b;
            }
        }
    }

    /// The loss `L(θ)` of one window and its gradient with respect to `θ` (p x k x n), for
    /// context features `phi` (p) and revealed disturbances `w_window` (h x n, 1 ≤ h ≤ k).
    /// Returns `(loss, grad)`; grad rows j ≥ h are zero.
    pub fn loss_grad_theta(
        &self,
        kind: LossKind,
        w_window: &[f64],
        h: usize,
        phi: &[f64],
        theta: &[f64],
    ) -> Result<(f64, Vec<f64>)> {
        let (n, k) = (self.n, self.horizon);
        let p = phi.len();
        if h == 0 || h > k {
            return Err(MpcError::shape(
                "w_window",
                format!("must have 1..={k} rows (the horizon), got {h}"),
            ));
        }
        check_len("w_window", w_window.len(), &[h, n], "h x n")?;
        if p == 0 {
            return Err(MpcError::shape("phi", "must have at least one feature"));
        }
        check_len("theta", theta.len(), &[p, k, n], "features x horizon x n")?;
        check_finite("w_window", w_window)?;
        check_finite("phi", phi)?;
        check_finite("theta", theta)?;
        let mut w_hat = vec![0.0; k * n];
        self.predict_into(phi, theta, h, &mut w_hat);
        let mut gw = vec![0.0; k * n];
        let mut scratch = vec![0.0; 3 * n];
        let loss = self.window_loss_grad(kind, w_window, &w_hat, h, &mut gw, &mut scratch);
        let mut grad = vec![0.0; p * k * n];
        for (i, &f) in phi.iter().enumerate() {
            for (g, v) in grad[i * k * n..i * k * n + h * n].iter_mut().zip(&gw[..h * n]) {
                *g = f * v;
            }
        }
        Ok((loss, grad))
    }

    #[allow(clippy::too_many_arguments)]
    fn check_online(
        &self,
        w: &[f64],
        phi: &[f64],
        p: usize,
        steps: usize,
        theta0: &[f64],
        radius: f64,
        grad_bound: f64,
    ) -> Result<()> {
        let (n, k) = (self.n, self.horizon);
        if p == 0 {
            return Err(MpcError::shape("phi", "must have at least one feature"));
        }
        check_len("w", w.len(), &[steps, n], "T x n")?;
        check_len("phi", phi.len(), &[steps, p], "T x p")?;
        check_len("theta0", theta0.len(), &[p, k, n], "p x k x n")?;
        if !(radius.is_finite() && radius > 0.0) {
            return Err(MpcError::param(
                "radius",
                format!("must be finite and > 0, got {radius}"),
            ));
        }
        if !(grad_bound.is_finite() && grad_bound > 0.0) {
            return Err(MpcError::param(
                "grad_bound",
                format!("must be finite and > 0, got {grad_bound}"),
            ));
        }
        check_finite("w", w)?;
        check_finite("phi", phi)?;
        check_finite("theta0", theta0)?;
        if norm(theta0) > radius * (1.0 + 1e-12) {
            return Err(MpcError::param(
                "theta0",
                format!("norm {} is outside the parameter ball of radius {radius}", norm(theta0)),
            ));
        }
        Ok(())
    }

    /// Runs the delayed, projected online gradient method of Theorem 1 on one episode:
    /// at step t predict with `θ_t`; once `w_t` is revealed, `θ_{t+1} = Π(θ_t − η_t l_{t−k+1})`
    /// with `l_s = ∇L_s(θ_s)` (zero for s < 0), `η_t = D / (G √(2(2k−1)(t+1)))`, `D = 2 radius`
    /// and `Π` the projection onto the ball `‖θ‖ ≤ radius`.
    /// Layouts: w (T x n), phi (T x p), theta0 (p x k x n).
    #[allow(clippy::too_many_arguments)]
    pub fn online_delayed_ogd(
        &self,
        kind: LossKind,
        w: &[f64],
        phi: &[f64],
        p: usize,
        steps: usize,
        theta0: &[f64],
        radius: f64,
        grad_bound: f64,
    ) -> Result<OnlineRun> {
        self.check_online(w, phi, p, steps, theta0, radius, grad_bound)?;
        Ok(self.online_unchecked(kind, w, phi, p, steps, theta0, radius, grad_bound))
    }

    #[allow(clippy::too_many_arguments)]
    fn online_unchecked(
        &self,
        kind: LossKind,
        w: &[f64],
        phi: &[f64],
        p: usize,
        steps: usize,
        theta0: &[f64],
        radius: f64,
        grad_bound: f64,
    ) -> OnlineRun {
        // One episode is the chain of one; `steps` may be 0 here (checked inputs only).
        self.chained_unchecked(kind, w, phi, p, &[steps], theta0, radius, grad_bound)
    }

    /// Runs the delayed, projected online gradient method of Theorem 1 on a sequence of
    /// episodes played one after another (global time τ = 0..S−1, S = Σ lengths). Episode e
    /// covers `[start_e, end_e)`; the window of step s is cut at its episode's end,
    /// `h_s = min(k, end_e(s) − s)` (predictions beyond are zero). After `w_τ` is revealed,
    /// `θ_{τ+1} = Π(θ_τ − η_τ l_{τ−k+1})` with `l_s = ∇L_s(θ_s)` on the truncated window
    /// (complete by τ = s + k − 1 because `s + h_s − 1 ≤ s + k − 1`), zero for s < 0, and
    /// `η_τ = D / (G √(2(2k−1)(τ+1)))` in GLOBAL τ: the step size does not restart at an
    /// episode start, so the chain is one Theorem 1 run of length S.
    /// With one episode this is `online_delayed_ogd` exactly (the same code path).
    /// Layouts: w (S x n), phi (S x p), theta0 (p x k x n).
    #[allow(clippy::too_many_arguments)]
    pub fn online_delayed_ogd_chained(
        &self,
        kind: LossKind,
        w: &[f64],
        phi: &[f64],
        p: usize,
        episode_lengths: &[usize],
        theta0: &[f64],
        radius: f64,
        grad_bound: f64,
    ) -> Result<OnlineRun> {
        if episode_lengths.is_empty() {
            return Err(MpcError::param("episode_lengths", "must list at least one episode"));
        }
        let mut steps: usize = 0;
        for (e, &len) in episode_lengths.iter().enumerate() {
            if len == 0 {
                return Err(MpcError::param(
                    "episode_lengths",
                    format!("every episode must have >= 1 step, episode {e} has 0"),
                ));
            }
            steps = steps
                .checked_add(len)
                .ok_or_else(|| MpcError::param("episode_lengths", "the total number of steps overflows"))?;
        }
        let n = self.n;
        if !w.len().is_multiple_of(n) {
            return Err(MpcError::shape(
                "w",
                format!("expected S x {n} values, got {} (not a multiple of {n})", w.len()),
            ));
        }
        if w.len() / n != steps {
            return Err(MpcError::shape(
                "episode_lengths",
                format!("sum to {steps} steps but w has {} rows", w.len() / n),
            ));
        }
        self.check_online(w, phi, p, steps, theta0, radius, grad_bound)?;
        Ok(self.chained_unchecked(kind, w, phi, p, episode_lengths, theta0, radius, grad_bound))
    }

    #[allow(clippy::too_many_arguments)]
    fn chained_unchecked(
        &self,
        kind: LossKind,
        w: &[f64],
        phi: &[f64],
        p: usize,
        episode_lengths: &[usize],
        theta0: &[f64],
        radius: f64,
        grad_bound: f64,
    ) -> OnlineRun {
        let (n, k) = (self.n, self.horizon);
        let kn = k * n;
        let steps: usize = episode_lengths.iter().sum();
        // ends[s] = end (exclusive, global) of the episode holding step s
        let mut ends = Vec::with_capacity(steps);
        let mut start = 0;
        for &len in episode_lengths {
            ends.extend(std::iter::repeat_n(start + len, len));
            start += len;
        }
        let horizon_at = |s: usize| k.min(ends[s] - s);
        let diameter = 2.0 * radius;
        let mut theta = theta0.to_vec();
        let mut w_hat = vec![0.0; steps * kn];
        let mut losses = vec![f64::NAN; steps];
        let mut grad_norms = vec![f64::NAN; steps];
        let mut done = vec![false; steps];
        let mut gw = vec![0.0; kn];
        let mut scratch = vec![0.0; 3 * n];
        let eta_scale = diameter / (grad_bound * (2.0 * (2.0 * k as f64 - 1.0)).sqrt());
        for t in 0..steps {
            let h = horizon_at(t);
            self.predict_into(&phi[t * p..(t + 1) * p], &theta, h, &mut w_hat[t * kn..(t + 1) * kn]);
            // w_t is now revealed: the window of s = t − k + 1 (h_s ≤ k rows) is complete.
            if t + 1 >= k {
                let s = t + 1 - k;
                let hs = horizon_at(s);
                let m = hs * n;
                let loss = self.window_loss_grad(
                    kind,
                    &w[s * n..(s + hs) * n],
                    &w_hat[s * kn..s * kn + m],
                    hs,
                    &mut gw,
                    &mut scratch,
                );
                let phis = &phi[s * p..(s + 1) * p];
                losses[s] = loss;
                grad_norms[s] = norm(phis) * norm(&gw[..m]);
                done[s] = true;
                let eta = eta_scale / ((t + 1) as f64).sqrt();
                for (i, &f) in phis.iter().enumerate() {
                    if f == 0.0 {
                        continue;
                    }
                    // rows j ≥ h_s of the gradient are zero
                    for (th, g) in theta[i * kn..i * kn + m].iter_mut().zip(&gw[..m]) {
                        *th -= eta * f * g;
                    }
                }
                let nrm = norm(&theta);
                if nrm > radius {
                    let scale = radius / nrm;
                    theta.iter_mut().for_each(|v| *v *= scale);
                }
            }
        }
        // Losses of the last k − 1 windows of the chain (never used by an update).
        for s in 0..steps {
            if done[s] {
                continue;
            }
            let h = horizon_at(s);
            let loss = self.window_loss_grad(
                kind,
                &w[s * n..(s + h) * n],
                &w_hat[s * kn..s * kn + h * n],
                h,
                &mut gw,
                &mut scratch,
            );
            losses[s] = loss;
            grad_norms[s] = norm(&phi[s * p..(s + 1) * p]) * norm(&gw[..h * n]);
        }
        OnlineRun {
            w_hat,
            losses,
            grad_norms,
            theta_final: theta,
        }
    }

    /// Loss and its gradient with respect to explicit predictions for one window:
    /// `w_window`, `w_hat` both h x n (1 ≤ h ≤ k). Returns `(L, ∇_ŵ L)` (h x n); with
    /// `ŵ = Θ φ` the θ-gradient is `φ ⊗ ∇_ŵ L`.
    pub fn loss_grad_prediction(
        &self,
        kind: LossKind,
        w_window: &[f64],
        h: usize,
        w_hat: &[f64],
    ) -> Result<(f64, Vec<f64>)> {
        let (n, k) = (self.n, self.horizon);
        if h == 0 || h > k {
            return Err(MpcError::shape(
                "w_window",
                format!("must have 1..={k} rows (the horizon), got {h}"),
            ));
        }
        check_len("w_window", w_window.len(), &[h, n], "h x n")?;
        check_len("w_hat", w_hat.len(), &[h, n], "h x n, the rows of w_window")?;
        check_finite("w_window", w_window)?;
        check_finite("w_hat", w_hat)?;
        let mut grad = vec![0.0; h * n];
        let mut scratch = vec![0.0; 3 * n];
        let loss = self.window_loss_grad(kind, w_window, w_hat, h, &mut grad, &mut scratch);
        Ok((loss, grad))
    }

    /// `online_delayed_ogd` on E independent episodes in parallel (rayon; `threads` as in
    /// `rollout_batch`). Layouts: w (E x T x n), phi (E x T x p); theta0 is shared.
    #[allow(clippy::too_many_arguments)]
    pub fn online_delayed_ogd_batch(
        &self,
        kind: LossKind,
        w: &[f64],
        phi: &[f64],
        p: usize,
        episodes: usize,
        steps: usize,
        theta0: &[f64],
        radius: f64,
        grad_bound: f64,
        threads: Option<usize>,
    ) -> Result<Vec<OnlineRun>> {
        let n = self.n;
        check_len("w", w.len(), &[episodes, steps, n], "E x T x n")?;
        check_len("phi", phi.len(), &[episodes, steps, p], "E x T x p")?;
        if episodes > 0 {
            self.check_online(&w[..steps * n], &phi[..steps * p], p, steps, theta0, radius, grad_bound)?;
        }
        check_finite("w", w)?;
        check_finite("phi", phi)?;
        let run = || -> Vec<OnlineRun> {
            (0..episodes)
                .into_par_iter()
                .map(|e| {
                    let we = &w[e * steps * n..(e + 1) * steps * n];
                    let pe = &phi[e * steps * p..(e + 1) * steps * p];
                    self.online_unchecked(kind, we, pe, p, steps, theta0, radius, grad_bound)
                })
                .collect()
        };
        match threads {
            None => Ok(run()),
            Some(0) => Err(MpcError::param("threads", "must be >= 1")),
            Some(t) => {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(t)
                    .build()
                    .map_err(|e| MpcError::Internal(format!("thread pool: {e}")))?;
                Ok(pool.install(run))
            }
        }
    }

    /// Per-step exact loss discrepancy of the tailored loss, `LD_t = ‖∇L_t − ∇(ψ_t'Hψ_t)‖`.
    /// The difference of the two gradients does not depend on θ (both losses share
    /// `∂ψ/∂θ`, and `ψ_t − ψ̂_t = (F')^k v_{t+k}` is data only), so the sup over Θ in the
    /// definition of LD is attained everywhere: `LD_t = 2 ‖φ_t‖ ‖[M_j' H (F')^k v_{t+k}]_{j<k}‖`
    /// for t + k ≤ T − 1 and 0 at the end of the episode. Layouts: w (T x n), phi_norms (T).
    pub fn tailored_loss_discrepancy(&self, w: &[f64], phi_norms: &[f64], steps: usize) -> Result<Vec<f64>> {
        let (n, k) = (self.n, self.horizon);
        check_len("phi_norms", phi_norms.len(), &[steps], "T")?;
        check_finite("phi_norms", phi_norms)?;
        let v = self.disturbance_sums(w, steps)?;
        let mut out = vec![0.0; steps];
        let mut e = vec![0.0; n];
        let mut tmp = vec![0.0; n];
        let mut he = vec![0.0; n];
        let mut g = vec![0.0; n];
        for t in 0..steps {
            if t + k >= steps {
                break; // ψ̂_t = ψ_t: the window reaches the end of the episode
            }
            // e = (F')^k v_{t+k} = F' ((F')^{k−1} v_{t+k}); the stored M_j include P, so
            // apply F' k times directly.
            e.copy_from_slice(&v[(t + k) * n..(t + k + 1) * n]);
            for _ in 0..k {
                tmp.iter_mut().for_each(|x| *x = 0.0);
                gemv_acc(&mut tmp, &self.ft_rm, &e, 1.0);
                std::mem::swap(&mut e, &mut tmp);
            }
            he.iter_mut().for_each(|x| *x = 0.0);
            gemv_acc(&mut he, &self.h_rm, &e, 1.0);
            let mut sq = 0.0;
            for j in 0..k {
                g.iter_mut().for_each(|x| *x = 0.0);
                gemv_t_acc(&mut g, self.theory_ftp(j), &he, 1.0);
                sq += g.iter().map(|x| x * x).sum::<f64>();
            }
            out[t] = 2.0 * phi_norms[t] * sq.sqrt();
        }
        Ok(out)
    }

    /// `ψ̂' H ψ̂` of a window with explicit predictions (h x n each), for cross-checks.
    pub fn tailored_window_loss(&self, w_window: &[f64], w_hat: &[f64], h: usize) -> Result<f64> {
        let n = self.n;
        if h > self.horizon {
            return Err(MpcError::shape(
                "w_window",
                format!("has {h} rows, more than the horizon {}", self.horizon),
            ));
        }
        check_len("w_window", w_window.len(), &[h, n], "h x n")?;
        check_len("w_hat", w_hat.len(), &[h, n], "h x n")?;
        let mut psi = vec![0.0; n];
        for j in 0..h {
            let e: Vec<f64> = (0..n).map(|l| w_window[j * n + l] - w_hat[j * n + l]).collect();
            gemv_acc(&mut psi, self.theory_ftp(j), &e, 1.0);
        }
        Ok(quad_form(&self.h_rm, &psi))
    }
}

#[cfg(test)]
mod tests;
