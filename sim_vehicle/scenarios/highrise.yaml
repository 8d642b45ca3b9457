# A realistic high-rise floor plate (40 m x 28 m), the hard case: a solid central core (lifts
# and stairs) ringed by a 2.4 m corridor, six enclosed offices reached through 1.6 m door
# openings (fire-egress width), a lobby where the UAVs arrive from the stair and an open-plan
# area to the east. Walls are 0.2 m thick. From outside an office almost nothing inside it is
# in line of sight. Materials (UWB loss and delay, ITU-R P.2040-2; docs/scenarios.md): a
# reinforced-concrete core and facade, drywall (plasterboard) corridor walls and partitions,
# wooden desks and table, a steel cabinet.
name: highrise
description: >-
  40 m x 28 m office floor: central core, ring corridor, three offices south and three north
  behind 1.6 m doors, a west lobby with the start box, an east open-plan area. 0.2 m walls,
  furniture.
area: [[0, 0], [40, 0], [40, 28], [0, 28]]
material: drywall  # every obstacle that names no other: the walls and partitions
exterior_material: concrete  # the facade
obstacles:
  - {name: core, rect: [14, 11, 26, 17], material: concrete}
  # South wall line y = 8.5, one door per office.
  - {name: wall-s-1, rect: [0, 8.4, 5.0, 8.6]}
  - {name: wall-s-2, rect: [6.6, 8.4, 19.2, 8.6]}
  - {name: wall-s-3, rect: [20.8, 8.4, 33.4, 8.6]}
  - {name: wall-s-4, rect: [35.0, 8.4, 40, 8.6]}
  # North wall line y = 19.5.
  - {name: wall-n-1, rect: [0, 19.4, 5.0, 19.6]}
  - {name: wall-n-2, rect: [6.6, 19.4, 19.2, 19.6]}
  - {name: wall-n-3, rect: [20.8, 19.4, 33.4, 19.6]}
  - {name: wall-n-4, rect: [35.0, 19.4, 40, 19.6]}
  # Partitions between offices.
  - {name: part-s-1, rect: [13.2, 0, 13.4, 8.4]}
  - {name: part-s-2, rect: [26.6, 0, 26.8, 8.4]}
  - {name: part-n-1, rect: [13.2, 19.6, 13.4, 28]}
  - {name: part-n-2, rect: [26.6, 19.6, 26.8, 28]}
  # Furniture.
  - {name: desk-sw, rect: [3, 2.5, 7, 4], material: wood}
  - {name: desk-s, rect: [18, 3, 22, 4.5], material: wood}
  - {name: cabinet-se, rect: [36, 1, 39, 2.5], material: metal}
  - {name: desk-nw, rect: [6, 24, 9, 25.5], material: wood}
  - {name: desk-n, rect: [16, 23, 20, 24.5], material: wood}
  - {name: table-e, rect: [32, 12.5, 35, 15.5], material: wood}
start_box: {min: [0.2, 8.8], max: [11.4, 19.2]}
uavs: 78
initial_speed_m_s: 0.5
grid_resolution_m: 0.5
time_limit_s: 400
vehicle: {v_max_m_s: 2.0, a_max_m_s2: 3.0, body_radius_m: 0.25}
sensor: {sectors: 72, min_range_m: 0.1, max_range_m: 8.0, rate_hz: 5}
uwb: {los_range_m: 15.0, max_range_m: 40.0}
tags:
  - {node_id: 200, path: [[5, 14], [12.5, 10], [20, 10], [20, 6], [20, 10], [12.5, 10]], speed_m_s: 1.2}
