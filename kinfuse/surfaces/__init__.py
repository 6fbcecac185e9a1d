"""Interactive surfaces: where each fused person points, looks, stands and touches, in the
pixels of the room's displays (docs/surfaces.md).

- model: the surfaces file (read strictly, write atomically), Surface rectangles.
- geometry: rays and planes, vectorised over rays and surfaces.
- smoothing: the causal 1-euro filter (live) and the look-ahead smoother (files).
- gestures: which arm points (extended, raised, held still), per person over time.
- fields: the per-body fields of one fused frame (pointing, looking, touching, distance, zone).
- events: the event vocabulary with hysteresis and minimum holds.
- annotate: the one hook into fuse's output path, a writer wrapper (kinfuse.fuse never imports
  this package: the CLI hands the wrapper in).
"""
