# Measured poses of sample_data's two sensors, for `kinfuse calibrate examples/poses.yaml
# -o measured.json --method manual` (format: kinfuse/calibrate/manual.py). World: z up, mm;
# yaw 0 looks along +x, pitch < 0 looks down.
sensors:
  sensor0: {position_mm: [250, 2700, 1890], yaw_deg: 1.5, pitch_deg: -29.5, roll_deg: 0}
  sensor1: {position_mm: [2700, 250, 1830], yaw_deg: 93, pitch_deg: -26.5, roll_deg: 0.5}
