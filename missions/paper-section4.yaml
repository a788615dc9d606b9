# Section 4 of the paper (Fig. 3): six fixed-wing UAVs, switching topologies G1 -> G2 -> G3,
# non-symmetric time-varying delays. Typos and gaps resolved in docs/paper.md (S1-S12).
# Frame: x east, y north, z up (metres); heading counter-clockwise from +x (degrees here).
name: paper-section4
description: Six UAVs form an arrowhead under switching topologies and non-symmetric delays.

fleet:
  profile: fixed-wing
  vehicles:                      # Table 1
    - {id: 1, position: [20, 66, 50],  speed: 15, heading_deg: 36,  climb_rate: 4}
    - {id: 2, position: [60, 56, 10],  speed: 35, heading_deg: -36, climb_rate: 3}
    - {id: 3, position: [10, 96, 40],  speed: 55, heading_deg: 45,  climb_rate: 2}
    - {id: 4, position: [90, 56, 330], speed: 75, heading_deg: -45, climb_rate: 1}
    - {id: 5, position: [43, 86, 350], speed: 65, heading_deg: -20, climb_rate: 5}
    - {id: 6, position: [60, 86, 240], speed: 90, heading_deg: 45,  climb_rate: 3}

formations:                      # docs/paper.md S9: the arrowhead, offsets r_i in metres
  arrowhead:
    1: [0, 0, 0]
    2: [-40, 40, 0]
    3: [-80, 80, 0]
    4: [-80, 0, 0]
    5: [-80, -80, 0]
    6: [-40, -40, 0]

reference:                       # docs/paper.md S4: zeta* = 50 m/s along +x, z* = 300 m
  speed: 50
  heading_deg: 0
  altitude: 300

gains: {k1: 0.6, k2: 1.1, k3: 0.66}          # Table 2; velocity gain 2/k2 (docs/paper.md S3)
autopilot: {tau_v: 10, tau_z: 0.3, tau_zdot: 0.3}

limits:                          # Table 2, SI units; "g" is converted at 9.81 m/s^2
  speed: [10, 600]               # m/s
  accel: [-5 g, 5 g]             # tangential acceleration (Eq. 6 v-dot)
  heading_rate: [-90 deg/s, 90 deg/s]   # +-pi/2 rad/s
  climb_rate: [-30, 30]          # m/s
  climb_accel: [-5, 5]           # m/s^2 (Table 2 prints m/s^-1)

pinning: altitude                # docs/paper.md S4: pin z to the virtual leader only

# Edges are [from, to, delay class]: "to" receives "from"'s state with that delay.
# tau2 = tau_{i,i+1} (i hears i+1), tau3 = tau_{i+1,i} (i+1 hears i)  (docs/paper.md S3, S10)
topologies:
  G1:
    edges: [[2, 1, tau2], [1, 2, tau3], [5, 4, tau2], [4, 5, tau3]]
  G2:
    edges: [[3, 2, tau2], [2, 3, tau3], [6, 5, tau2], [5, 6, tau3]]
  G3:
    edges: [[3, 4, tau3], [6, 1, tau3]]

switching:
  sequence: [G1, G2, G3]         # periodic G1 -> G2 -> G3 -> G1 ...
  dwell: 0.5                     # s

delays:                          # docs/paper.md S7, default 'sin' processes
  self: {model: sinusoid, bound: 0.01, frequency: 1.0, phase: 0.0}   # tau1 = tau_ii
  links:
    tau2: {model: sinusoid, bound: 0.07, frequency: 0.7, phase: 1.0}
    tau3: {model: sinusoid, bound: 0.08, frequency: 0.5, phase: 2.0}

simulation:
  duration: 150                  # s
  dt: 0.01                       # s, controller period and the projection's delta-t (docs/paper.md S8)
