"""`inspect`: what is in any kinfuse file, as summaries (dicts) and a top-view picture."""

from kinfuse.inspect.plot import plot_inputs, plot_top_view
from kinfuse.inspect.summary import inspect_path, summarize_stream, timing_stats

__all__ = ["inspect_path", "plot_inputs", "plot_top_view", "summarize_stream", "timing_stats"]
