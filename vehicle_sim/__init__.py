"""Simulated vehicles: the paper's autopilot model and (SITL) MAVLink autopilots.

* the plant is the paper's Eq. 5 autopilot model, :mod:`gcs.core.model` (pure numpy, shared
  with the controller's predictor and the offline simulator);
* :class:`vehicle_sim.engine.SitlEngine` / :class:`vehicle_sim.engine.FleetConfig` — a
  simulated fleet with no I/O (datagrams in, datagrams out, exact sim time);
* :class:`vehicle_sim.server.SitlServer` — that fleet on UDP, one socket per vehicle;
* ``python -m vehicle_sim`` — the command line (:mod:`vehicle_sim.cli`).

See ``docs/sitl.md``.
"""
