"""Fusion: match and merge every sensor's skeletons into one list of people per instant."""

from kinfuse.fuse.pipeline import MATCHERS, FuseSummary, fuse_streams

__all__ = ["MATCHERS", "FuseSummary", "fuse_streams"]
