//! The battery MPC's parameters: the required three, the optional ones with their defaults, and
//! the range checks every constructor runs.

use crate::error::{MpcError, Result};

/// Parameters of the battery MPC (all validated by [`BatteryParams::validate`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BatteryParams {
    /// Prediction horizon h (steps), ≥ 1.
    pub horizon: usize,
    /// Usable energy capacity E_cap (kWh), > 0.
    pub capacity_kwh: f64,
    /// Maximum grid-charging power P_max (kW), > 0.
    pub max_power_kw: f64,
    /// Step length Δt (hours), > 0.
    pub dt_h: f64,
    /// Constant charging efficiency η the controller assumes, in (0, 1].
    pub efficiency: f64,
    /// Spill penalty λ (currency per unit of SoC spilled), ≥ 0.
    pub spill_penalty: f64,
    /// Regularization ρ on u² (currency), > 0.
    pub regularization: f64,
    /// Clarabel's iteration limit, in [1, [`BatteryParams::MAX_ITER_LIMIT`]].
    pub max_iter: u32,
}

/// The optional parameters of [`BatteryParams::with_options`]; `None` takes the default.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct BatteryOptions {
    pub dt_h: Option<f64>,
    pub efficiency: Option<f64>,
    pub spill_penalty: Option<f64>,
    pub regularization: Option<f64>,
    /// Signed so that a negative request is reported as such, not wrapped.
    pub max_iter: Option<i64>,
}

impl BatteryParams {
    /// Default step length Δt (h).
    pub const DEFAULT_DT_H: f64 = 1.0;
    /// Default controller efficiency η.
    pub const DEFAULT_EFFICIENCY: f64 = 0.95;
    /// Default spill penalty λ (currency per SoC unit).
    pub const DEFAULT_SPILL_PENALTY: f64 = 0.01;
    /// Default regularization ρ (currency).
    pub const DEFAULT_REGULARIZATION: f64 = 1e-3;
    /// Default Clarabel iteration limit.
    pub const DEFAULT_MAX_ITER: u32 = 200;
    /// Largest accepted iteration limit (a guard against a typo turning a failure into a hang).
    pub const MAX_ITER_LIMIT: u32 = 100_000;

    /// Parameters with every optional one at its default.
    pub fn new(horizon: i64, capacity_kwh: f64, max_power_kw: f64) -> Result<Self> {
        Self::with_options(horizon, capacity_kwh, max_power_kw, BatteryOptions::default())
    }

    /// Parameters from the required three and the optional ones (`None` = default), validated.
    pub fn with_options(horizon: i64, capacity_kwh: f64, max_power_kw: f64, opts: BatteryOptions) -> Result<Self> {
        if horizon < 1 {
            return Err(MpcError::InvalidHorizon {
                arg: "horizon".into(),
                value: horizon,
            });
        }
        let max_iter = opts.max_iter.unwrap_or(Self::DEFAULT_MAX_ITER as i64);
        if !(1..=Self::MAX_ITER_LIMIT as i64).contains(&max_iter) {
            return Err(MpcError::param(
                "max_iter",
                format!("must lie in [1, {}], got {max_iter}", Self::MAX_ITER_LIMIT),
            ));
        }
        let p = BatteryParams {
            horizon: usize::try_from(horizon).map_err(|_| MpcError::param("horizon", "does not fit in usize"))?,
            capacity_kwh,
            max_power_kw,
            dt_h: opts.dt_h.unwrap_or(Self::DEFAULT_DT_H),
            efficiency: opts.efficiency.unwrap_or(Self::DEFAULT_EFFICIENCY),
            spill_penalty: opts.spill_penalty.unwrap_or(Self::DEFAULT_SPILL_PENALTY),
            regularization: opts.regularization.unwrap_or(Self::DEFAULT_REGULARIZATION),
            max_iter: max_iter as u32,
        };
        p.validate()?;
        Ok(p)
    }

    /// Checks every range (the fields are public, so a hand-built value is checked too).
    pub fn validate(&self) -> Result<()> {
        fn positive(arg: &str, v: f64) -> Result<()> {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(MpcError::param(arg, format!("must be finite and > 0, got {v}")))
            }
        }
        if self.horizon < 1 {
            return Err(MpcError::InvalidHorizon {
                arg: "horizon".into(),
                value: self.horizon as i64,
            });
        }
        positive("capacity_kwh", self.capacity_kwh)?;
        positive("max_power_kw", self.max_power_kw)?;
        positive("dt_h", self.dt_h)?;
        positive("regularization", self.regularization)?;
        if !(self.efficiency.is_finite() && self.efficiency > 0.0 && self.efficiency <= 1.0) {
            return Err(MpcError::param(
                "efficiency",
                format!("must lie in (0, 1], got {}", self.efficiency),
            ));
        }
        if !(self.spill_penalty.is_finite() && self.spill_penalty >= 0.0) {
            return Err(MpcError::param(
                "spill_penalty",
                format!("must be finite and >= 0, got {}", self.spill_penalty),
            ));
        }
        if !(1..=Self::MAX_ITER_LIMIT).contains(&self.max_iter) {
            return Err(MpcError::param(
                "max_iter",
                format!("must lie in [1, {}], got {}", Self::MAX_ITER_LIMIT, self.max_iter),
            ));
        }
        Ok(())
    }

    /// κ = P_max Δt / E_cap: SoC added by one step of full-rate charging before losses.
    pub fn kappa(&self) -> f64 {
        self.max_power_kw * self.dt_h / self.capacity_kwh
    }
}
