"""The tool's name and version, as stamped into every layer it writes."""

__version__ = "0.1.0"
TOOL_NAME = "usd-retarget"
