//! The closed-loop episode specialised at compile time for small state and input sizes.
//!
//! With `n` and `m` known to the compiler every mat-vec product is unrolled into straight-line
//! code; the generic loop spends most of its time in loop and slice overhead of 2- to 4-long
//! dot products. The common sizes are listed in `fixed_episode`; other sizes use the generic
//! loop in `rollout.rs`. Both compute the same law (results agree to rounding).

use std::array::from_fn;

use crate::linalg::dot;
use crate::lq_mpc::LqMpc;
use crate::rollout::Rollout;

fn rows<const R: usize, const C: usize>(rm: &[f64]) -> [[f64; C]; R] {
    from_fn(|i| from_fn(|j| rm[i * C + j]))
}

#[inline(always)]
fn mv<const R: usize, const C: usize>(m: &[[f64; C]; R], x: &[f64; C]) -> [f64; R] {
    from_fn(|i| {
        let mut s = 0.0;
        for j in 0..C {
            s += m[i][j] * x[j];
        }
        s
    })
}

#[inline(always)]
fn quad<const N: usize>(m: &[[f64; N]; N], x: &[f64; N]) -> f64 {
    let mx = mv(m, x);
    let mut s = 0.0;
    for i in 0..N {
        s += x[i] * mx[i];
    }
    s
}

fn episode<const N: usize, const M: usize>(
    mpc: &LqMpc,
    x0: &[f64],
    w: &[f64],
    w_hat: &[f64],
    steps: usize,
    record: bool,
) -> (f64, Option<Rollout>) {
    let k = mpc.horizon;
    let kn = k * N;
    let a: [[f64; N]; N] = rows(&mpc.a_rm);
    let b: [[f64; M]; N] = rows(&mpc.b_rm);
    let q: [[f64; N]; N] = rows(&mpc.q_rm);
    let r: [[f64; M]; M] = rows(&mpc.r_rm);
    let p: [[f64; N]; N] = rows(&mpc.p_rm);
    let gain: [[f64; N]; M] = rows(&mpc.k_rm);
    let mut rec = record.then(|| Rollout {
        states: Vec::with_capacity((steps + 1) * N),
        inputs: Vec::with_capacity(steps * M),
        stage_costs: Vec::with_capacity(steps),
        total_cost: 0.0,
    });
    let mut x: [f64; N] = from_fn(|i| x0[i]);
    if let Some(rc) = rec.as_mut() {
        rc.states.extend_from_slice(&x);
    }
    let mut total = 0.0;
    for t in 0..steps {
        let h = k.min(steps - t);
        let preds = &w_hat[t * kn..t * kn + h * N];
        let fb = mv(&gain, &x);
        let u: [f64; M] = from_fn(|i| -(fb[i] + dot(&mpc.gcat_rm[i * kn..i * kn + h * N], preds)));
        let stage = quad(&q, &x) + quad(&r, &u);
        total += stage;
        let ax = mv(&a, &x);
        let bu = mv(&b, &u);
        let wt = &w[t * N..(t + 1) * N];
        x = from_fn(|i| ax[i] + bu[i] + wt[i]);
        if let Some(rc) = rec.as_mut() {
            rc.states.extend_from_slice(&x);
            rc.inputs.extend_from_slice(&u);
            rc.stage_costs.push(stage);
        }
    }
    total += quad(&p, &x);
    if let Some(rc) = rec.as_mut() {
        rc.total_cost = total;
    }
    (total, rec)
}

/// The episode through the specialised kernel, or `None` when (n, m) is not one of the
/// compiled sizes. Inputs are assumed checked (lengths as in `LqMpc::rollout`).
pub(crate) fn fixed_episode(
    mpc: &LqMpc,
    x0: &[f64],
    w: &[f64],
    w_hat: &[f64],
    steps: usize,
    record: bool,
) -> Option<(f64, Option<Rollout>)> {
    macro_rules! sizes {
        ($(($n:literal, $m:literal)),*) => {
            match (mpc.n, mpc.m) {
                $(($n, $m) => Some(episode::<$n, $m>(mpc, x0, w, w_hat, steps, record)),)*
                _ => None,
            }
        };
    }
    sizes!(
        (1, 1),
        (2, 1),
        (2, 2),
        (3, 1),
        (3, 2),
        (3, 3),
        (4, 1),
        (4, 2),
        (4, 3),
        (4, 4),
        (5, 1),
        (5, 2),
        (6, 1),
        (6, 2),
        (6, 3),
        (8, 2),
        (8, 4)
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::noise;
    use nalgebra::DMatrix;

    /// Every compiled size gives the generic loop's trajectory, to rounding.
    #[test]
    fn specialised_sizes_match_the_generic_loop() {
        let sizes = [
            (1, 1),
            (2, 1),
            (2, 2),
            (3, 1),
            (3, 2),
            (3, 3),
            (4, 1),
            (4, 2),
            (4, 3),
            (4, 4),
            (5, 1),
            (5, 2),
            (6, 1),
            (6, 2),
            (6, 3),
            (8, 2),
            (8, 4),
        ];
        for (i, &(n, m)) in sizes.iter().enumerate() {
            let seed = 10 * i as u64;
            let a = DMatrix::from_row_slice(n, n, &noise(n * n, seed)) * (0.9 / (n as f64).sqrt());
            let b = DMatrix::from_row_slice(n, m, &noise(n * m, seed + 1));
            let q = DMatrix::identity(n, n);
            let r = DMatrix::identity(m, m) * 0.5;
            let k = 3;
            let mpc = LqMpc::new(a, b, q, r, k).unwrap();
            let steps = 17;
            let x0 = noise(n, seed + 2);
            let w = noise(steps * n, seed + 3);
            let w_hat = noise(steps * k as usize * n, seed + 4);
            let (fixed_cost, fixed) = fixed_episode(&mpc, &x0, &w, &w_hat, steps, true).expect("compiled size");
            let (generic_cost, generic) = mpc.rollout_generic(&x0, &w, &w_hat, steps, true);
            let (fixed, generic) = (fixed.unwrap(), generic.unwrap());
            assert!(
                (fixed_cost - generic_cost).abs() <= 1e-12 * generic_cost.abs().max(1.0),
                "n={n} m={m}"
            );
            for (u, v) in fixed
                .states
                .iter()
                .zip(&generic.states)
                .chain(fixed.inputs.iter().zip(&generic.inputs))
            {
                assert!((u - v).abs() <= 1e-12 * v.abs().max(1.0), "n={n} m={m}: {u} vs {v}");
            }
        }
        assert!(fixed_episode(
            &LqMpc::new(
                DMatrix::identity(7, 7) * 0.5,
                DMatrix::identity(7, 7),
                DMatrix::identity(7, 7),
                DMatrix::identity(7, 7),
                2
            )
            .unwrap(),
            &[0.0; 7],
            &[],
            &[],
            0,
            false
        )
        .is_none());
    }
}
