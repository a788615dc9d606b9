"""Formation agents: the paper's distributed protocol, one process per vehicle.

Each agent reads its own autopilot over MAVLink (the service's links, plausibility checks
and TIMESYNC: :mod:`gcs.service.fleet_links`), publishes its time-stamped state on
``formation/<fleet>/agents/<id>/state`` (:mod:`gcs.agent.payload`), hears its
in-neighbours' states (:mod:`gcs.agent.neighbours`), computes its own row of the same
``gcs.core`` law with the delays it measures from the time stamps (:mod:`gcs.agent.law`)
and sends its own setpoints (:mod:`gcs.agent.agent`). docs/agents.md describes the wire
format, the topics, the clocks and what an agent does when it loses its neighbours or
the broker.

``gcs serve --agents`` is :mod:`gcs.agent.supervisor`: it gives the agents their mission
(:mod:`gcs.agent.mission_msg`, checked again by each agent) at one mission time and
records their states, commanding no vehicle; ``gcs demo --agents`` is
:mod:`gcs.agent.demo`.
"""
