"""Simulated vehicles: the paper's autopilot model and (SITL) MAVLink autopilots.

* :mod:`vehicle_sim.model` — the paper's Eq. 5 autopilot model (pure numpy);
* :class:`vehicle_sim.engine.SitlEngine` / :class:`vehicle_sim.engine.FleetConfig` — a
  simulated fleet with no I/O (datagrams in, datagrams out, exact sim time);
* :class:`vehicle_sim.server.SitlServer` — that fleet on UDP, one socket per vehicle;
* ``python -m vehicle_sim`` — the command line (:mod:`vehicle_sim.cli`).

See ``docs/sitl.md``.
"""
