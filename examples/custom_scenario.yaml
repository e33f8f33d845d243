# A custom scenario written from docs/scenario.md alone: six users in a 600 m x 600 m urban block, a
# VLM answer of 20 tokens, a small weight on the users' transmit powers.  Every field is spelled out;
# any field left out takes the default listed in docs/scenario.md.
name: urban-block
area: {x: [-300, 300], y: [-300, 300]}      # metres
uav:
  start: [0, -300, 120]                     # x, y, z in metres: the south edge, 120 m up
  altitude: [60, 250]                       # h_min, h_max (m)
  max_speed_xy: 80                          # m/s
  max_speed_z: 15                           # m/s
slot_s: 1.0                                 # seconds per slot
horizon_slots: 40                           # slots per episode
channel:
  preset: urban                             # fills los_a, los_b, eta_los_db, eta_nlos_db
  fading: rayleigh
  noise_dbm: -100
vlm:
  profile: llava-hr-paper
  output_tokens: 20                         # longer answers: T_proc doubles
objective:
  zeta: 10                                  # seconds per watt of sum power
users:                                      # x, y, h in metres
  - {position: [-250, 250, 0], queries: 2, min_accuracy: 0.67, bandwidth_hz: 2.0e6, max_power_w: 0.2}
  - {position: [200, 220, 0], queries: 2, min_accuracy: 0.67}
  - {position: [-100, 0, 10], queries: 1, min_accuracy: 0.60}
  - {position: [150, -50, 0]}               # defaults: 1 query, accuracy 0.60, 1 MHz, 0.1 W, 0.1 s downlink
  - {position: [-220, -200, 0], downlink_s: 0.2}
  - {position: [250, -250, 0], max_power_w: 0.05}
