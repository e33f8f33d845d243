# Users drawn uniformly in the area for every episode (half high-demand), for policies that generalise.
name: random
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
layout: random
num_users: 4
high_demand_fraction: 0.5
