sensors:
  sensor0: {position_mm: [0, 0, 1500], yaw_deg: 123456789012345678901234567890, pitch_deg: -10, roll_deg: 0}
