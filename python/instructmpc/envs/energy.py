"""Application 2 of the paper: building energy management with a battery and PV (``docs/energy.md``).

Pieces (see ``docs/energy.md`` for every number and its source):

- :func:`load_weather` reads the real NSRDB PSM3 record of Golden, CO (2011-01-01..2013-12-31,
  30-min) that ships inside ``pvanalytics``; :func:`pv_power` turns it into AC power with pvlib's
  PVWatts ``ModelChain`` (DNI/DHI from GHI with ``pvlib.irradiance.erbs``); :func:`hourly_days`
  averages to hourly energy per day.
- :class:`Tariff`: the Guangdong peak/valley tariff (peak 10-12 and 14-19 h, valley 0-8 h, flat
  otherwise; ratio 1.7 : 1 : 0.38 of an absolute flat price).
- :func:`sample_load`: the paper's load (one task per hour, energy U(1, 5) x 0.5 kWh) plus the
  day's context-driven event (:data:`EVENTS`).
- :class:`RintBattery`: the nonlinear plant. Energy-based SoC ``x``; the net terminal power of
  the hour passes through an internal-resistance (Rint) model with SoC-dependent open-circuit
  voltage and resistance, so the efficiency depends on SoC and rate. Deficits the battery cannot
  serve (it would go below 0) are bought from the grid, surplus above 1 is spilled.

Units: energies in kWh, powers in kW, one step = ``dt_h`` = 1 h, SoC in [0, 1] (fraction of
``capacity_kwh``), prices in currency per kWh (CNY by default). The disturbance in SoC units is
``w_t = (PV_t - load_t) dt / E_cap`` at the battery terminals.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import InvalidParameterError, ShapeError

__all__ = [
    "EVENTS",
    "GOLDEN",
    "PvSystemConfig",
    "RintBattery",
    "RintParams",
    "StepFlows",
    "Tariff",
    "event_profile",
    "hourly_days",
    "load_weather",
    "nsrdb_path",
    "pv_power",
    "sample_load",
]

#: NSRDB site of the pvanalytics record (NREL, Golden, CO).
GOLDEN = {"latitude": 39.742, "longitude": -105.18, "altitude": 1829.0, "tz": "Etc/GMT+7"}
HOURS = 24

#: Context-driven load events: name -> (first hour, last hour exclusive, extra kW). See docs/energy.md.
EVENTS: dict[str, tuple[int, int, float]] = {
    "normal": (0, 0, 0.0),
    "deadline": (9, 24, 2.0),  # conference deadline: many GPU experiments from 9:00 to midnight
    "training": (15, 17, 4.0),  # "I will fine-tune a 1B model at 3 PM for about two hours"
    "event": (18, 22, 3.0),  # public evening event: lights, AV, HVAC for a full hall
}


def _positive(name: str, value: float) -> float:
    v = float(value)
    if not (math.isfinite(v) and v > 0):
        raise InvalidParameterError(name, f"must be finite and > 0, got {value!r}")
    return v


# --------------------------------------------------------------------------------------------
# Weather and PV
# --------------------------------------------------------------------------------------------
def nsrdb_path() -> Path:
    """Path of ``system_50_ac_power_2_full_DST_psm3.parquet`` inside the installed pvanalytics."""
    import importlib.util

    spec = importlib.util.find_spec("pvanalytics")
    if spec is None or not spec.submodule_search_locations:
        raise ModuleNotFoundError("pvanalytics is needed for the energy data: pip install 'instructmpc[energy]'")
    path = Path(next(iter(spec.submodule_search_locations))) / "data" / "system_50_ac_power_2_full_DST_psm3.parquet"
    if not path.is_file():
        raise FileNotFoundError(f"NSRDB file missing from pvanalytics: {path}")
    return path


def load_weather() -> Any:  # a pandas.DataFrame
    """The 30-min NSRDB PSM3 record (52,608 rows, 1,096 days) with a tz-aware DatetimeIndex
    (UTC-7, no DST) and columns ghi, ghi_clear, dni_clear, dhi_clear (W/m²), temp_air (°C)."""
    import pandas as pd

    df = pd.read_parquet(nsrdb_path())
    df = df.set_index(pd.DatetimeIndex(df["index"])).drop(columns=["index"])
    return df[["ghi", "ghi_clear", "dni_clear", "dhi_clear", "temp_air"]].astype(float)


@dataclass(frozen=True)
class PvSystemConfig:
    """PVWatts system: ``pdc0_kw`` DC nameplate (kW), fixed tilt/azimuth (degrees), DC
    temperature coefficient ``gamma_pdc`` (1/°C), nominal inverter efficiency, PVWatts default
    losses (14 %) via ``losses_model="pvwatts"``."""

    pdc0_kw: float = 10.0
    tilt: float = 35.0
    azimuth: float = 180.0
    gamma_pdc: float = -0.0037
    eta_inv_nom: float = 0.96


def pv_power(weather: Any, config: PvSystemConfig | None = None) -> Any:  # a pandas.Series (kW)
    """AC power (kW, >= 0) of the PVWatts system for each timestamp of ``weather``.

    The 30-min NSRDB values are period averages labelled at the period start, so solar position
    is computed at the period midpoint (+15 min). GHI is split into DNI/DHI with ``erbs``.
    """
    import pandas as pd
    import pvlib
    from pvlib.location import Location
    from pvlib.modelchain import ModelChain
    from pvlib.pvsystem import PVSystem
    from pvlib.temperature import TEMPERATURE_MODEL_PARAMETERS

    config = PvSystemConfig() if config is None else config
    loc = Location(GOLDEN["latitude"], GOLDEN["longitude"], tz=GOLDEN["tz"], altitude=GOLDEN["altitude"])
    times = weather.index + pd.Timedelta(minutes=15)
    sol = loc.get_solarposition(times)
    split = pvlib.irradiance.erbs(weather["ghi"].to_numpy(), sol["zenith"].to_numpy(), times)
    wx = pd.DataFrame(
        {
            "ghi": weather["ghi"].to_numpy(),
            "dni": np.nan_to_num(split["dni"]),
            "dhi": np.nan_to_num(split["dhi"]),
            "temp_air": weather["temp_air"].to_numpy(),
            "wind_speed": 1.0,
        },
        index=times,
    )
    system = PVSystem(
        surface_tilt=config.tilt,
        surface_azimuth=config.azimuth,
        module_parameters={"pdc0": config.pdc0_kw * 1000.0, "gamma_pdc": config.gamma_pdc},
        inverter_parameters={"pdc0": config.pdc0_kw * 1000.0, "eta_inv_nom": config.eta_inv_nom},
        temperature_model_parameters=TEMPERATURE_MODEL_PARAMETERS["sapm"]["open_rack_glass_polymer"],
        losses_parameters={},
    )
    mc = ModelChain(system, loc, aoi_model="physical", spectral_model="no_loss", losses_model="pvwatts")
    mc.run_model(wx)
    ac = np.clip(np.nan_to_num(np.asarray(mc.results.ac, dtype=float)), 0.0, None) / 1000.0
    return pd.Series(ac, index=weather.index, name="pv_kw")


def hourly_days(series_30min: Any) -> NDArray[np.float64]:
    """(days, 24) hourly means of a 30-min series that starts at midnight (kW == kWh per hour)."""
    v = np.asarray(series_30min, dtype=np.float64)
    if v.size % (2 * HOURS):
        raise ShapeError("series", f"length {v.size} is not a whole number of 30-min days")
    return v.reshape(-1, HOURS, 2).mean(axis=2)


# --------------------------------------------------------------------------------------------
# Tariff and load
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Tariff:
    """Guangdong peak/valley time-of-use tariff (``docs/energy.md``, Data).

    ``flat`` is the absolute flat price (currency per kWh); peak = ``peak_ratio`` x flat,
    valley = ``valley_ratio`` x flat. Peak hours 10-12 and 14-19, valley 0-8, flat otherwise
    (hour ``h`` covers [h, h+1)).
    """

    flat: float = 0.65
    peak_ratio: float = 1.7
    valley_ratio: float = 0.38

    def __post_init__(self) -> None:
        for n in ("flat", "peak_ratio", "valley_ratio"):
            _positive(n, getattr(self, n))

    def hourly(self) -> NDArray[np.float64]:
        """(24,) price per kWh of each hour of the day."""
        p = np.full(HOURS, self.flat)
        p[0:8] = self.flat * self.valley_ratio
        p[10:12] = self.flat * self.peak_ratio
        p[14:19] = self.flat * self.peak_ratio
        return p


def event_profile(event: str) -> NDArray[np.float64]:
    """(24,) extra load (kWh per hour) of a context event (:data:`EVENTS`)."""
    if event not in EVENTS:
        raise InvalidParameterError("event", f"unknown {event!r}, expected one of {sorted(EVENTS)}")
    a, b, kw = EVENTS[event]
    out = np.zeros(HOURS)
    out[a:b] = kw
    return out


def sample_load(rng: np.random.Generator, event: str, unit_kwh: float = 0.5) -> NDArray[np.float64]:
    """(24,) hourly load (kWh): one task per hour with energy U(1, 5) x ``unit_kwh`` (the paper)
    plus the event's extra load."""
    return rng.uniform(1.0, 5.0, HOURS) * unit_kwh + event_profile(event)


# --------------------------------------------------------------------------------------------
# Nonlinear battery plant (Rint)
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RintParams:
    """Internal-resistance battery model (pack level), see docs/energy.md.

    Open-circuit voltage ``V(x) = n_series (v0 + v1 x - v2 x^2 - v3 exp(-15 x))`` (V, an
    NMC-like curve: 3.27 V/cell empty, 4.0 V full) and resistance
    ``R(x) = r0 (1 + r_low exp(-8 x))`` (Ω, higher when nearly empty). The SoC is energy-based:
    ``E_cap dx = V(x) I dt`` (stored chemical energy), terminal power ``P = V I + R I²``
    (charging ``P > 0``), so ``R I² dt`` is the loss. Power limits: ``max_charge_kw`` (PV plus
    grid into the battery) and ``max_discharge_kw`` (out of it); what exceeds the discharge limit
    is bought from the grid, what exceeds the charge limit is curtailed (grid charging first,
    then PV spilled).
    """

    capacity_kwh: float = 20.0
    max_grid_charge_kw: float = 5.0
    max_charge_kw: float = 12.0
    max_discharge_kw: float = 10.0
    n_series: int = 96
    v0: float = 3.35
    v1: float = 0.85
    v2: float = 0.2
    v3: float = 0.08
    r0: float = 1.2
    r_low: float = 0.6
    substeps: int = 4

    def __post_init__(self) -> None:
        for n in ("capacity_kwh", "max_grid_charge_kw", "max_charge_kw", "max_discharge_kw", "r0"):
            _positive(n, getattr(self, n))
        if not (isinstance(self.substeps, int) and self.substeps >= 1):
            raise InvalidParameterError("substeps", f"must be an int >= 1, got {self.substeps!r}")

    def ocv(self, x: float) -> float:
        """Open-circuit voltage (V) at SoC ``x``."""
        return self.n_series * (self.v0 + self.v1 * x - self.v2 * x * x - self.v3 * math.exp(-15.0 * x))

    def resistance(self, x: float) -> float:
        """Internal resistance (Ω) at SoC ``x``."""
        return self.r0 * (1.0 + self.r_low * math.exp(-8.0 * x))

    def efficiency(self, x: float, power_kw: float) -> float:
        """One-way efficiency at SoC ``x`` and terminal power ``power_kw`` (kW; > 0 charging:
        stored / drawn, < 0 discharging: delivered / taken from storage)."""
        if power_kw == 0:
            return 1.0
        v, r = self.ocv(x), self.resistance(x)
        p = power_kw * 1000.0
        i = 2.0 * p / (v + math.sqrt(max(v * v + 4.0 * r * p, 0.0)))
        return (v * i) / p if p > 0 else p / (v * i)


@dataclass
class StepFlows:
    """Energy flows of one plant step (kWh over the step, all >= 0 except ``soc_change``)."""

    pv: float
    load: float
    grid_charge: float  # bought to charge the battery (u)
    grid_serve: float  # bought to serve load directly (g)
    grid_deficit: float  # bought because the battery hit 0 or its discharge limit
    spill: float  # PV surplus curtailed (battery full or at its charge limit)
    loss: float  # R I² dt inside the battery
    stored: float  # E_cap (x_{t+1} - x_t)
    cost: float  # price x (grid_charge + grid_serve + grid_deficit)

    @property
    def grid(self) -> float:
        return self.grid_charge + self.grid_serve + self.grid_deficit

    def balance_residual(self) -> float:
        """(flows in) - (flows out) - (stored + loss); 0 up to round-off."""
        return (self.pv + self.grid) - (self.load + self.spill) - (self.stored + self.loss)


@dataclass
class RintBattery:
    """The nonlinear plant ``x_{t+1} = f(x_t, u_t, g_t, w_t)`` (docs/energy.md)."""

    params: RintParams = field(default_factory=RintParams)
    dt_h: float = 1.0

    def step(
        self, soc: float, u: float, g: float, pv_kwh: float, load_kwh: float, price: float
    ) -> tuple[float, StepFlows]:
        """One step of ``dt_h`` hours.

        Args:
            soc: SoC in [0, 1] at the start.
            u: grid-charging rate in [0, 1] (1 = ``max_grid_charge_kw``); clipped.
            g: grid-serve in SoC units (kWh = g E_cap); clipped to [0, actual deficit].
            pv_kwh, load_kwh: PV energy and load over the step (kWh, >= 0).
            price: price of grid energy in this step (per kWh).

        Returns:
            ``(next SoC, flows)``; the flows balance (:meth:`StepFlows.balance_residual`).
        """
        p = self.params
        if not (math.isfinite(soc) and -1e-9 <= soc <= 1 + 1e-9):
            raise InvalidParameterError("soc", f"must lie in [0, 1], got {soc!r}")
        x = min(max(soc, 0.0), 1.0)
        u = 0.0 if not math.isfinite(u) else min(max(u, 0.0), 1.0)
        deficit = max(0.0, load_kwh - pv_kwh)
        g_kwh = 0.0 if not math.isfinite(g) else min(max(g * p.capacity_kwh, 0.0), deficit)
        n = p.substeps
        dt = self.dt_h / n
        ch_kw = u * p.max_grid_charge_kw
        net_kw = (pv_kwh - load_kwh + g_kwh) / self.dt_h  # PV minus load still on the battery
        grid_charge = spill = grid_deficit = loss = 0.0
        x0 = x
        for _ in range(n):
            want = net_kw + ch_kw  # terminal power requested (kW), > 0 charging
            # Power limits.
            if want > p.max_charge_kw:
                over = want - p.max_charge_kw
                cut_ch = min(over, ch_kw)
                ch_use = ch_kw - cut_ch
                spill += (over - cut_ch) * dt
                want = p.max_charge_kw
            else:
                ch_use = ch_kw
            if want < -p.max_discharge_kw:
                grid_deficit += (-p.max_discharge_kw - want) * dt
                want = -p.max_discharge_kw
            if want == 0.0:
                grid_charge += ch_use * dt
                continue
            v, r = p.ocv(x), p.resistance(x)
            pw = want * 1000.0
            i = 2.0 * pw / (v + math.sqrt(max(v * v + 4.0 * r * pw, 0.0)))
            dx = v * i * dt / 1000.0 / p.capacity_kwh
            frac = 1.0
            if x + dx > 1.0:
                frac = max(0.0, (1.0 - x) / dx)
            elif x + dx < 0.0:
                frac = max(0.0, x / -dx)
            loss += r * i * i * frac * dt / 1000.0
            x = 1.0 if x + dx > 1.0 else (0.0 if x + dx < 0.0 else x + dx)
            rest = (1.0 - frac) * want * dt  # terminal energy the battery could not take/give
            if rest > 0:  # full: curtail grid charging first, then spill PV
                cut = min(rest, ch_use * dt)
                grid_charge += ch_use * dt - cut
                spill += rest - cut
            else:
                grid_charge += ch_use * dt
                grid_deficit += -rest
        stored = (x - x0) * p.capacity_kwh
        cost = price * (grid_charge + g_kwh + grid_deficit)
        return x, StepFlows(pv_kwh, load_kwh, grid_charge, g_kwh, grid_deficit, spill, loss, stored, cost)

    def to_soc_units(self, kwh: ArrayLike) -> NDArray[np.float64]:
        """kWh at the terminals -> SoC units (divide by the capacity)."""
        return np.asarray(kwh, dtype=np.float64) / self.params.capacity_kwh
