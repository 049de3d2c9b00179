"""Runnable examples of the bridges.

- :mod:`.tank`: a do-mpc MPC of a gravity-drained tank whose inflow events are announced in the
  operator's log (``python -m instructmpc.integrations.examples.tank --out results/do-mpc``);
  :mod:`.tank_plant` is the plant, :mod:`.tank_events` the events, messages and scenarios.
"""
