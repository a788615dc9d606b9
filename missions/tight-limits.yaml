# Limits that bind often (issue 10): a 30 m/s speed band, 2 m/s^2 of tangential
# acceleration, 0.3 rad/s of heading rate, 5 m/s of climb and 1 m/s^2 of climb
# acceleration. Six fixed-wing UAVs start inside every limit but scattered in speed,
# heading and altitude, and form the paper's arrowhead under the paper's switching
# topologies and delays. Corrected mode must keep all five limits on the realised states
# (it does: 0 violations) and still reach the formation.
name: tight-limits
description: The arrowhead with limits that bind for most of the first minute.

fleet:
  profile: fixed-wing
  vehicles:
    - {id: 1, position: [0, 60, 280],    speed: 42, heading_deg: 30,  climb_rate: 4}
    - {id: 2, position: [60, 0, 310],    speed: 68, heading_deg: -40, climb_rate: -3}
    - {id: 3, position: [-40, 140, 295], speed: 55, heading_deg: 60,  climb_rate: 2}
    - {id: 4, position: [90, 60, 320],   speed: 45, heading_deg: -25, climb_rate: -4.5}
    - {id: 5, position: [20, -90, 270],  speed: 65, heading_deg: 10,  climb_rate: 5}
    - {id: 6, position: [40, 110, 300],  speed: 50, heading_deg: -60, climb_rate: 0}

formations:
  arrowhead:
    1: [0, 0, 0]
    2: [-40, 40, 0]
    3: [-80, 80, 0]
    4: [-80, 0, 0]
    5: [-80, -80, 0]
    6: [-40, -40, 0]

reference: {speed: 50, heading_deg: 0, altitude: 300}

gains: {k1: 0.6, k2: 1.1, k3: 0.66}
autopilot: {tau_v: 10, tau_z: 0.3, tau_zdot: 0.3}

limits:
  speed: [40, 70]                    # m/s
  accel: [-2, 2]                     # m/s^2, tangential
  heading_rate: [-0.3 rad/s, 0.3 rad/s]
  climb_rate: [-5, 5]                # m/s
  climb_accel: [-1, 1]               # m/s^2

pinning: altitude

topologies:
  G1:
    edges: [[2, 1, tau2], [1, 2, tau3], [5, 4, tau2], [4, 5, tau3]]
  G2:
    edges: [[3, 2, tau2], [2, 3, tau3], [6, 5, tau2], [5, 6, tau3]]
  G3:
    edges: [[3, 4, tau3], [6, 1, tau3]]

switching:
  sequence: [G1, G2, G3]
  dwell: 0.5

delays:
  self: {model: sinusoid, bound: 0.01, frequency: 1.0, phase: 0.0}
  links:
    tau2: {model: sinusoid, bound: 0.07, frequency: 0.7, phase: 1.0}
    tau3: {model: sinusoid, bound: 0.08, frequency: 0.5, phase: 2.0}

simulation:
  duration: 200
  dt: 0.01
