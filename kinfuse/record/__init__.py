"""Getting sessions on disk: device backends (live k4a, MKV playback, simulator) and the writer."""
