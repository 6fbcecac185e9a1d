sensors:
  sensor0: {position_mm: [1e308, 0, 1500], yaw_deg: 0}
