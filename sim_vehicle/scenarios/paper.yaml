# Section 4 of the paper in metres (the paper works in dm): a 70 m x 70 m floor with disjoint
# blocks in the spirit of its Fig. 2, 78 UAVs entering the top-left 15 m x 15 m box at 1 m/s.
name: paper
description: >-
  The paper's simulation scenario (section 4): 70 m x 70 m, start box x in [0, 15],
  y in [55, 70], 78 UAVs at |v0| = 1 m/s, C0 = 40, relay distance 5 m. Disjoint blocks.
area: [[0, 0], [70, 0], [70, 70], [0, 70]]
# Solid blocks 4-10 m across in a high-rise: structural cores and shafts, reinforced concrete
# (docs/scenarios.md).
material: concrete
obstacles:
  - {name: block-1, rect: [20, 57, 24, 65]}
  - {name: block-2, rect: [36, 58, 46, 62]}
  - {name: block-3, rect: [57, 52, 62, 62]}
  - {name: block-4, rect: [6, 40, 15, 44]}
  - {name: block-5, rect: [28, 38, 32, 47]}
  - {name: block-6, rect: [44, 40, 53, 44]}
  - {name: block-7, rect: [9, 20, 13, 29]}
  - {name: block-8, rect: [24, 21, 34, 25]}
  - {name: block-9, rect: [47, 22, 51, 31]}
  - {name: block-10, rect: [16, 5, 24, 9]}
  - {name: block-11, rect: [34, 6, 38, 12]}
  - {name: block-12, rect: [54, 7, 62, 10]}
  - {name: block-13, rect: [60, 28, 65, 32]}
start_box: {min: [0, 55], max: [15, 70]}
uavs: 78
initial_speed_m_s: 1.0
grid_resolution_m: 0.5
time_limit_s: 240
vehicle: {v_max_m_s: 2.5, a_max_m_s2: 3.0, body_radius_m: 0.25}
sensor: {sectors: 72, min_range_m: 0.1, max_range_m: 8.0, rate_hz: 5}
uwb: {los_range_m: 15.0, max_range_m: 40.0}
tags:
  - {node_id: 200, path: [[55, 48]], speed_m_s: 0.0}
law:
  coverage: {C0: 40}
  relay_distance_m: 5.0
