"""Bridges from fused people to the tools users build in.

Files (`kinfuse export`): csv_out (long and wide CSV), trc (OpenSim / Pose2Sim markers),
c3d (ezc3d), bvh (bvhio: a skeleton per person, rotations solved from the fused positions);
tracks reads a fused file into per-person arrays on one time grid for all of them.
Live (`kinfuse fuse --osc / --lsl`): osc (OSC 1.0 bundles over UDP), lsl (pylsl outlets),
sinks (what the fuse pipelines call per fused frame, and the pacing of file replays).
docs/bridges.md is the reference.
"""
