//! The argument checks of [`BatteryMpc::solve`] and [`BatteryMpc::solve_scenarios`], which run
//! before any solver is touched.

use super::mpc::BatteryMpc;
use crate::error::{check_finite, check_len, MpcError, Result};

impl BatteryMpc {
    fn check_soc(soc: f64) -> Result<()> {
        if soc.is_finite() && (0.0..=1.0).contains(&soc) {
            Ok(())
        } else {
            Err(MpcError::param("soc", format!("must lie in [0, 1], got {soc}")))
        }
    }

    fn check_prices(&self, prices: &[f64]) -> Result<()> {
        let h = self.horizon();
        check_len("prices", prices.len(), &[h], "the horizon h")?;
        check_finite("prices", prices)
    }

    /// Checks the arguments of [`solve`](Self::solve).
    pub fn check_inputs(&self, soc: f64, w_hat: &[f64], prices: &[f64]) -> Result<()> {
        let h = self.horizon();
        Self::check_soc(soc)?;
        check_len("w_hat", w_hat.len(), &[h], "the horizon h")?;
        self.check_prices(prices)?;
        check_finite("w_hat", w_hat)?;
        Ok(())
    }

    /// Checks the arguments of [`solve_scenarios`](Self::solve_scenarios) and returns the
    /// normalised weights.
    pub fn check_scenario_inputs(
        &self,
        soc: f64,
        w_scen: &[f64],
        scenarios: usize,
        weights: &[f64],
        prices: &[f64],
    ) -> Result<Vec<f64>> {
        let h = self.horizon();
        Self::check_soc(soc)?;
        if scenarios == 0 {
            return Err(MpcError::shape(
                "w_scen",
                "has no scenarios (S = 0); at least one is needed",
            ));
        }
        check_len("w_scen", w_scen.len(), &[scenarios, h], "S x h")?;
        check_len("weights", weights.len(), &[scenarios], "the number of scenarios S")?;
        self.check_prices(prices)?;
        check_finite("w_scen", w_scen)?;
        check_finite("weights", weights)?;
        if let Some((i, v)) = weights.iter().enumerate().find(|(_, v)| **v < 0.0) {
            return Err(MpcError::param(
                "weights",
                format!("must be >= 0, got {v} at index {i}"),
            ));
        }
        // Divide by the largest first so that huge finite weights cannot overflow the sum.
        let top = weights.iter().fold(0.0_f64, |a, &b| a.max(b));
        if top <= 0.0 {
            return Err(MpcError::param(
                "weights",
                "sum to 0; at least one weight must be positive",
            ));
        }
        let scaled: Vec<f64> = weights.iter().map(|w| w / top).collect();
        let total: f64 = scaled.iter().sum();
        Ok(scaled.iter().map(|w| w / total).collect())
    }
}
