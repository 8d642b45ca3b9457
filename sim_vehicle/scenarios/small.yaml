# A 20 m x 20 m room with one pillar: fast end-to-end runs with 8 UAVs.
name: small
description: A 20 m x 20 m room with one pillar, 8 UAVs entering mid-way along the west wall.
area: [[0, 0], [20, 0], [20, 20], [0, 20]]
material: concrete  # a 1.5 m structural pillar (docs/scenarios.md)
obstacles:
  - {name: pillar, rect: [12, 11, 13.5, 12.5]}
start_box: {min: [0, 7.5], max: [5, 12.5]}
uavs: 8
initial_speed_m_s: 0.5
grid_resolution_m: 0.5
time_limit_s: 120
tags:
  - {node_id: 200, path: [[15, 5], [15, 15], [5, 5]], speed_m_s: 1.0}
