# Link emulator of the compose stack (python -m protocol.linkemu --config ...).
# Six links, one per vehicle of missions/paper-section4.yaml, with the delays the
# networked demo (`gcs demo`, gcs/demo.py) derives from that mission:
#   downlink (telemetry, vehicle -> service): the paper's tau2 = 70 ms/2 (1 + sin(2 pi 0.7 t + 1))
#   uplink   (setpoints, service -> vehicle): the paper's tau1 = 10 ms/2 (1 + sin(2 pi t))
# The inter-vehicle delays tau2/tau3 of the consensus law are applied by the service
# itself from the mission; these are the radio links on top. Reference: docs/linkemu.md.
links: 6
vehicle_host: 0.0.0.0      # inside the container: accept the fleet from the network
vehicle_port: 14540        # vehicle k sends to linkemu:14540 + k - 1
gcs_host: service          # the formation service's compose service name (resolved at start)
gcs_port: 14640            # link k forwards to service:14640 + k - 1 (gcs serve --base-port)
seed: 0                    # the mission's seed
default:
  downlink:
    delay: {model: sinusoid, bound: 70 ms, frequency: 0.7, phase: 1.0}
  uplink:
    delay: {model: sinusoid, bound: 10 ms, frequency: 1.0, phase: 0.0}
