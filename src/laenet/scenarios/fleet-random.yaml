# Four UAVs over a 2 km x 2 km district, one at 150 m above each corner; 16 users drawn for every episode
# (half high-demand), re-associated per episode (beyond the paper, docs/fleets.md#fleet-k-uavs-beyond-the-paper).
name: fleet-random
area: {x: [-1000, 1000], y: [-1000, 1000]}
uav:
  start: [-1000, -1000, 150]
  altitude: [50, 300]
  max_speed_xy: 100
  max_speed_z: 20
uavs:
  - {start: [-1000, -1000, 150]}
  - {start: [1000, -1000, 150]}
  - {start: [1000, 1000, 150]}
  - {start: [-1000, 1000, 150]}
min_separation_m: 10
association: kmeans
slot_s: 1.0
horizon_slots: 80
channel:
  preset: paper
  fading: rayleigh
vlm:
  profile: llava-hr-paper
  output_tokens: 10
objective:
  zeta: 0
layout: random
num_users: 16
high_demand_fraction: 0.5
