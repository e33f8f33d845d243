# User distribution I (paper Fig. 6): two high-demand users far away in the north-west,
# two low-demand users close to the UAV start.
name: dist-i
area: {x: [-500, 500], y: [-500, 500]}
uav:
  start: [-500, -500, 150]
  altitude: [50, 300]
  max_speed_xy: 100
  max_speed_z: 20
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
