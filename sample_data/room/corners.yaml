# The display's corners as measured from sensor0 (its camera frame: x right, y down,
# z forward, mm): `kinfuse surfaces fit --corners` takes them to the world.
frame: sensor0
units: mm
surfaces:
  display:
    pixels: [3840, 2160]
    corners:  # top-left, top-right, bottom-right, bottom-left, seen from the room
      - [-1234, -447, 1143]
      - [-2344, -891, 2746]
      - [-2344, 193, 3047]
      - [-1234, 637, 1443]
