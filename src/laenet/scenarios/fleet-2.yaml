# Two UAVs, eight users: dist-i's users in the west; in the east two high-demand users near the second start and
# dist-ii's two low-demand users in the north-east (beyond the paper,
# docs/fleets.md#fleet-k-uavs-beyond-the-paper). The UAVs start at the two southern corners.
name: fleet-2
area: {x: [-500, 500], y: [-500, 500]}
uav:
  start: [-500, -500, 150]
  altitude: [50, 300]
  max_speed_xy: 100
  max_speed_z: 20
uavs:
  - {start: [-500, -500, 150]}
  - {start: [500, -500, 150]}
min_separation_m: 10
association: kmeans
slot_s: 1.0
horizon_slots: 50
channel:
  preset: paper
  fading: rayleigh
vlm:
  profile: llava-hr-paper
  output_tokens: 10
objective:
  zeta: 0
users:
  - {position: [-400, 350, 0], queries: 2, min_accuracy: 0.67, bandwidth_hz: 1.0e6, max_power_w: 0.1, downlink_s: 0.1}
  - {position: [-250, 450, 0], queries: 2, min_accuracy: 0.67, bandwidth_hz: 1.0e6, max_power_w: 0.1, downlink_s: 0.1}
  - {position: [-350, -300, 0], queries: 1, min_accuracy: 0.60, bandwidth_hz: 1.0e6, max_power_w: 0.1, downlink_s: 0.1}
  - {position: [-200, -400, 0], queries: 1, min_accuracy: 0.60, bandwidth_hz: 1.0e6, max_power_w: 0.1, downlink_s: 0.1}
  - {position: [350, -300, 0], queries: 2, min_accuracy: 0.67, bandwidth_hz: 1.0e6, max_power_w: 0.1, downlink_s: 0.1}
  - {position: [200, -400, 0], queries: 2, min_accuracy: 0.67, bandwidth_hz: 1.0e6, max_power_w: 0.1, downlink_s: 0.1}
  - {position: [300, 400, 0], queries: 1, min_accuracy: 0.60, bandwidth_hz: 1.0e6, max_power_w: 0.1, downlink_s: 0.1}
  - {position: [400, 250, 0], queries: 1, min_accuracy: 0.60, bandwidth_hz: 1.0e6, max_power_w: 0.1, downlink_s: 0.1}
