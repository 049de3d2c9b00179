"""Bridges from instructmpc's forecasts to other control libraries.

- :mod:`instructmpc.integrations.do_mpc`: an :class:`~instructmpc.Forecast` into do-mpc's
  time-varying parameters, and do-mpc's multi-stage scenario tree from the forecast's most
  probable scenarios (``docs/do-mpc.md``).

Importing this package imports no third-party library; each bridge imports its library on first
use and names the extra to install when it is missing.
"""
