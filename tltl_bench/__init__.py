"""tltl-bench: formally specified, safe, multi-agent reinforcement learning."""

__version__ = "0.1.0"
